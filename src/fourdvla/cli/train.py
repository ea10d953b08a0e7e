"""``fourdvla train``: a named recipe on an episode store, its fields set on the command line or
in a configuration file, parsed by tyro (``fourdvla.train.recipes``).

``--recipe`` and ``--config`` are read first, since they decide the defaults the other options
override and show in ``--help``; tyro then reads everything, the recipe's fields at the top level
(``--max-steps``, ``--model.window``) beside the run's own options (``--data``, ``--resume``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Annotated

import tyro

from fourdvla.train.recipes import RECIPES, REGISTRY, Recipe, get_recipe, load_recipe

RECIPE_HELP = f"The named recipe to start from: {', '.join(RECIPES)}."


@dataclass(frozen=True)
class TrainCommand:
    """Train a 4D-VLA recipe on an episode store. Pick the recipe with --recipe (or a --config
    file), then set any of its fields: --max-steps 3, --model.window 5, --model.views
    agentview,robot0_eye_in_hand. The values shown are the chosen recipe's."""

    # The recipe's fields at the top level; they read values (--augment false), as the recipes'
    # key=value strings do, where the run's own switches (--resume) are flags.
    settings: Annotated[Recipe, tyro.conf.arg(name="", help=""), tyro.conf.FlagConversionOff]
    recipe: Annotated[str, tyro.conf.arg(help=RECIPE_HELP)] = ""
    config: str = ""
    """YAML / JSON file of recipe fields over the named recipe; a run's recipe.json repeats it."""
    data: str = ""
    """Episode store or sharded dataset to train on."""
    out: str = ""
    """Run folder: recipe.json, checkpoints, logs, the final model."""
    resume: bool = False
    """Continue from the run folder's latest checkpoint."""
    allow_changed_config: bool = False
    """With --resume: go on although the recipe differs from the run's recipe.json."""
    plan: bool = False
    """Print the memory plan (per GPU, DDP and FSDP, 1-64 GPUs) for the recipe and exit."""
    wandb: bool = False
    """Also log to Weights & Biases."""
    wandb_project: str = "fourdvla"
    """The tracker project: wandb's, and TensorBoard's folder under <out>/tensorboard/."""
    wandb_entity: str = ""
    """wandb's entity (user or team); empty: wandb's default."""
    wandb_run_name: str = ""
    """wandb's run name; empty: the run folder's name."""


def parse_command(argv: list[str]) -> TrainCommand:
    """The train command's options (tyro exits with its message on a bad one)."""
    first = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    first.add_argument("--recipe", default="")
    first.add_argument("--config", default="")
    chosen, _ = first.parse_known_args(argv)
    if chosen.config:
        base = load_recipe(chosen.config, chosen.recipe)
    elif chosen.recipe:
        base = get_recipe(chosen.recipe)
    else:  # --help alone shows the fields with Recipe's own defaults
        base = Recipe(name="")
    command = tyro.cli(
        TrainCommand,
        prog="fourdvla train",
        args=argv,
        default=TrainCommand(settings=base, recipe=base.name, config=chosen.config),
        config=(tyro.conf.FlagCreatePairsOff,),
        registry=REGISTRY,
    )
    if not command.settings.name:
        raise ValueError(f"recipe: name one with --recipe ({', '.join(RECIPES)}) or --config")
    return command


def train_command(argv: list[str]) -> int:
    """Train a recipe on an episode store, or print its memory plan."""
    command = parse_command(argv)
    recipe = command.settings
    if command.plan:
        from fourdvla.train.plan import format_plan, memory_plan  # the train extra's package

        print(format_plan(recipe, *memory_plan(recipe)))
        return 0
    if not (command.data and command.out):
        raise ValueError("data and out: training needs --data STORE and --out FOLDER")
    if not command.wandb and (command.wandb_entity or command.wandb_run_name):
        raise ValueError("wandb-entity and wandb-run-name: name a wandb run; add --wandb")
    from fourdvla.train import train  # the train extra (accelerate), loaded to run only

    summary = train(
        recipe,
        command.data,
        command.out,
        resume=command.resume,
        wandb=command.wandb,
        allow_changed_config=command.allow_changed_config,
        wandb_project=command.wandb_project,
        wandb_entity=command.wandb_entity or None,
        wandb_run_name=command.wandb_run_name or None,
    )
    print(f"trained {summary['steps']} steps; model in {summary['model']}")
    for name, reason in summary["skipped_episodes"]:
        print(f"  skipped episode {name}: {reason}")
    return 0
