"""``fourdvla train``: a named recipe on an episode store."""

from __future__ import annotations

import argparse

from fourdvla.train import get_recipe, train


def train_command(args: argparse.Namespace) -> int:
    """Train a recipe on an episode store."""
    recipe = get_recipe(args.recipe).override(args.set or [])
    summary = train(recipe, args.data, args.out, resume=args.resume, wandb=args.wandb)
    print(f"trained {summary['steps']} steps; model in {summary['model']}")
    for name, reason in summary["skipped_episodes"]:
        print(f"  skipped episode {name}: {reason}")
    return 0
