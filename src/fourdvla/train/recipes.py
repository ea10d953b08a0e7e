"""Named training recipes: frozen dataclasses a user picks by name and overrides by field.

``droid-pretrain`` and ``libero-finetune`` carry the paper's hyperparameters (sections 4.2-4.3);
``demo-cpu`` is the small recipe the demo trains on two CPU cores.

The command line, the configuration files and ``Recipe.override`` all parse through tyro, the
configuration library openpi's training scripts use. tyro over draccus (LeRobot's): it builds the
parser from the dataclasses' types and per-field docstrings (so ``fourdvla train --help`` lists
every recipe and model field with its type and the chosen recipe's value), takes a default
instance (the named recipe) to override, and is actively maintained; draccus, a fork of pyrallis,
reads every value as YAML text, which would turn ``views=agentview,robot0_eye_in_hand`` into a
string. Configuration files (``--config run.yaml``) are read with PyYAML and fed to the same
parser, so a file's values are checked exactly as the command line's are.

The recipe's ``model`` holds only the FourDVLAConfig fields the recipe sets (``ModelFields``, a
TypedDict of optional keys): a field it leaves unset keeps the preset's default, or the
``init_from`` checkpoint's value. A field is set as ``--max-steps 3`` / ``--model.window 5`` on
the command line and as ``max_steps=3`` / ``model.window=5`` in ``Recipe.override``; tuples take
one comma-separated value (``model.views=agentview,robot0_eye_in_hand``) or one value per word,
booleans true/false (also yes/no, 1/0, any case).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Annotated, Literal, TypedDict

import docstring_parser
import tyro
import yaml
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec

from fourdvla.data.chaos import FrameChaos
from fourdvla.model.configuration import FourDVLAConfig

# The backbone comes from the preset or the init_from checkpoint, never from a recipe field.
BACKBONE_FIELDS = ("internvl", "backbone")
BOOLEANS = {"true": True, "false": False, "yes": True, "no": False, "1": True, "0": False}


def _config_docs() -> dict[str, str]:
    """Each FourDVLAConfig field's entry of its docstring (an entry may document several)."""
    params = docstring_parser.parse(FourDVLAConfig.__doc__).params
    docs: dict[str, str] = {}
    for param in params:
        for name in param.arg_name.split(" / "):
            docs[name.strip()] = param.description
    for f in fields(FourDVLAConfig):  # "window: ...; num_frames: k, ..." documents both
        if f.name not in docs:
            docs[f.name] = next(
                (p.description for p in params if f"{f.name}:" in p.description), ""
            )
    return {name: " ".join(text.split()) for name, text in docs.items()}


def _model_fields() -> type:
    hints = typing.get_type_hints(FourDVLAConfig)
    docs = _config_docs()
    keys = {
        f.name: Annotated[
            hints[f.name],
            tyro.conf.arg(
                help=f"{docs[f.name]} Unset: the init_from checkpoint's value, else {f.default!r}."
            ),
        ]
        for f in fields(FourDVLAConfig)
        if f.name not in BACKBONE_FIELDS
    }
    return TypedDict("ModelFields", keys, total=False)


# FourDVLAConfig's fields (its backbone aside) as optional keys, built from the dataclass so a
# field added there is a recipe field at once.
ModelFields = _model_fields()

# How a recipe's values are read from text. Booleans take a value (``--augment false``), as
# ``key=value`` strings need; tuples also take one comma-separated word.
PARSER_CONFIG = (tyro.conf.FlagConversionOff,)
REGISTRY = ConstructorRegistry()
_COMMA_RULE = object()  # marks a tuple the rule below has already seen, so tyro's own rule runs


@REGISTRY.primitive_rule
def _boolean(info) -> PrimitiveConstructorSpec | None:
    if info.type is not bool:
        return None

    def from_text(args: list[str]) -> bool:
        if args[0].lower() not in BOOLEANS:
            raise ValueError(f"{args[0]!r} is not a boolean (true or false)")
        return BOOLEANS[args[0].lower()]

    return PrimitiveConstructorSpec(
        nargs=1,
        metavar="{true,false}",
        instance_from_str=from_text,
        is_instance=lambda value: isinstance(value, bool),
        str_from_instance=lambda value: [str(value).lower()],
    )


@REGISTRY.primitive_rule
def _comma_separated(info) -> PrimitiveConstructorSpec | None:
    if info.type_origin is not tuple or _COMMA_RULE in info.markers:
        return None
    spec = ConstructorRegistry.get_primitive_spec(
        dataclasses.replace(info, markers=info.markers | {_COMMA_RULE})
    )
    if not isinstance(spec, PrimitiveConstructorSpec):
        return spec
    return dataclasses.replace(
        spec,
        nargs="*",
        instance_from_str=lambda args: spec.instance_from_str(
            [part for arg in args for part in arg.split(",") if part]
        ),
    )


@dataclass(frozen=True)
class Recipe:
    """How to train a 4D-VLA. Each field's docstring is its ``--help`` line; with a fourdvla
    ``init_from``, ``model``'s fields apply over the checkpoint's config and a part they resize
    (the head's chunk, the temporal table's window) starts afresh, named in the log. The chaos
    fields are the appendix's coordinate-system chaos (``fourdvla.data.chaos``): degrees about z
    and metres per axis for each (episode, camera) source. ``view_pool``: MV-Bench's six
    training views, each a source of samples where an episode has it."""

    name: tyro.conf.Suppress[str]
    """The named recipe it derives from."""
    preset: str = "tiny"
    """Model architecture (random init) when init_from is empty."""
    init_from: str = ""
    """InternVL checkpoint (transformers format) or fourdvla checkpoint to start at: a local
    folder or a Hub repository id (org/name, through huggingface_hub's cache)."""
    model: ModelFields = field(default_factory=dict)
    """FourDVLAConfig fields; over a fourdvla init_from's, a part they resize starts afresh."""
    normalization: Literal["bounds_q99", "droid_scale"] = "bounds_q99"
    """Action normalisation: bounds_q99 (fine-tuning) or droid_scale (pretraining)."""
    learning_rate: float = 4e-5
    """AdamW's peak learning rate (cosine schedule)."""
    weight_decay: float = 0.0
    """AdamW's weight decay, on weight matrices only."""
    warmup_ratio: float = 0.03
    """The cosine schedule's warm-up, a fraction of the total steps."""
    batch_size: int = 128
    """Global batch (all processes and accumulation steps together)."""
    grad_accumulation: int = 1
    """Micro-batches per optimizer step."""
    epochs: float = 20.0
    """Training length in epochs (max_steps, when set, wins)."""
    max_steps: int = 0
    """Training length in optimizer steps; 0: from epochs."""
    precision: Literal["bf16", "no"] = "bf16"
    """bf16 (autocast where the hardware has it, fp32 master weights) or no (fp32)."""
    augment: bool = True
    """The random-crop augmentation."""
    view_pool: tuple[str, ...] = ()
    """Cameras any of which feeds the primary view in training; empty: the view's own camera."""
    chaos_rotation_deg: float = 0.0
    """Coordinate chaos: each source's robot frame turned about z by up to this; 0: none."""
    chaos_translation_m: float = 0.0
    """Coordinate chaos: each source's robot frame moved by up to this per axis; 0: none."""
    num_workers: int = 4
    """DataLoader worker processes per training process."""
    checkpoint_every: int = 1000
    """Optimizer steps between checkpoints."""
    keep_last: int = 0
    """Checkpoints kept: once one is complete, all but the newest keep_last are deleted (as
    transformers' save_total_limit; the final model/ is never touched); 0 keeps every one."""
    log_every: int = 10
    """Optimizer steps between tracker (TensorBoard / wandb) logs."""
    max_grad_norm: float = 1.0
    """Gradient clipping."""
    gradient_checkpointing: bool = False
    """Recompute the language model's and a trained vision tower's layers in the backward pass
    (transformers' non-reentrant checkpointing): less activation memory, 18-28% more step time in
    benchmarks/train_throughput.py."""
    seed: int = 0
    """Everything random (init, data order, augmentation) derives from it."""

    def __post_init__(self):
        object.__setattr__(self, "view_pool", tuple(self.view_pool))
        if self.batch_size < 1 or self.grad_accumulation < 1:
            raise ValueError("batch_size and grad_accumulation must be >= 1")
        if self.batch_size % self.grad_accumulation:
            raise ValueError(
                f"batch_size {self.batch_size} is not a multiple of grad_accumulation "
                f"{self.grad_accumulation}"
            )
        for name in ("checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1 optimizer step, got {getattr(self, name)}")
        for name in ("max_steps", "num_workers", "weight_decay", "keep_last"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.epochs <= 0 and self.max_steps == 0:
            raise ValueError(f"epochs: must be > 0 when max_steps is 0, got {self.epochs}")
        if self.learning_rate <= 0 or self.max_grad_norm <= 0:
            raise ValueError("learning_rate and max_grad_norm must be > 0")
        if not 0 <= self.warmup_ratio < 1:
            raise ValueError(f"warmup_ratio: must be in [0, 1), got {self.warmup_ratio}")
        if self.precision not in ("bf16", "no"):
            raise ValueError(f"precision: {self.precision!r} is not 'bf16' or 'no'")
        if not 0 <= self.chaos_rotation_deg <= 180 or self.chaos_translation_m < 0:
            raise ValueError("chaos_rotation_deg must be in [0, 180], chaos_translation_m >= 0")
        if self.normalization not in ("bounds_q99", "droid_scale"):
            raise ValueError(f"normalization: unknown {self.normalization!r}")
        unknown = set(self.model) - set(ModelFields.__annotations__)
        if unknown:
            raise ValueError(f"model: unknown FourDVLAConfig fields {sorted(unknown)}")

    def override(self, assignments: Sequence[str]) -> Recipe:
        """A copy with ``key=value`` assignments applied: ``max_steps=3``, ``model.window=5``,
        ``model.views=agentview,robot0_eye_in_hand``; parsed as ``--key=value`` would be."""
        for item in assignments:
            if "=" not in item:
                raise ValueError(f"override: {item!r} is not key=value")
        return parse_recipe(self, [f"--{item}" for item in assignments])

    def model_config(self) -> FourDVLAConfig:
        return FourDVLAConfig.from_preset(self.preset, **self.model)

    def chaos(self) -> FrameChaos | None:
        """The recipe's coordinate-system chaos, seeded by the recipe (None without)."""
        if not (self.chaos_rotation_deg or self.chaos_translation_m):
            return None
        return FrameChaos(self.chaos_rotation_deg, self.chaos_translation_m, self.seed)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def parse_recipe(base: Recipe, args: Sequence[str]) -> Recipe:
    """``base`` with command-line arguments (``--max-steps 3``, ``--model.window=5``) applied.
    Raises ValueError with tyro's message for an unknown field or a value of the wrong type."""
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
            return tyro.cli(
                Recipe,
                default=base,
                args=list(args),
                prog="recipe",
                add_help=False,
                config=PARSER_CONFIG,
                registry=REGISTRY,
            )
    except SystemExit:
        # tyro draws its message in a box for a terminal: keep the words, less the box's title
        # line (the kind of error, which the message repeats) and its rules.
        body = printed.getvalue().partition("\n")[2].replace("run recipe --help", "")
        text = " ".join(re.sub(r"[\u2500-\u257f]+|-{3,}|For full helptext,", " ", body).split())
        raise ValueError(f"recipe {base.name}: {text}") from None


def as_arguments(values: dict, prefix: str = "") -> list[str]:
    """A mapping of field values (a configuration file's) as the arguments that set them: a
    nested mapping's keys under ``prefix.``, a list as one word per item."""
    args = []
    for key, value in values.items():
        if isinstance(value, dict):
            args += as_arguments(value, f"{prefix}{key}.")
        elif value is None:
            raise ValueError(f"{prefix}{key}: no value (null)")
        elif isinstance(value, (list, tuple)):
            args += [f"--{prefix}{key}", *(str(item) for item in value)]
        else:
            args.append(f"--{prefix}{key}={value}")
    return args


def load_recipe(path: str | Path, name: str = "") -> Recipe:
    """A configuration file (YAML, or JSON such as a run's ``recipe.json``): recipe fields over
    the named recipe (``name`` here, else the file's ``name``), its ``model`` fields merged into
    the recipe's. A run's ``recipe.json`` gives back the recipe it ran."""
    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f"config: cannot read {path} ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"config: {path} is not valid YAML: {yaml_problem(exc)}") from None
    if not isinstance(values, dict):
        raise ValueError(f"config: {path} is not a mapping of recipe fields")
    named = values.pop("name", "")
    if name and named and name != named:
        raise ValueError(f"config: {path} derives from recipe {named!r}, not {name!r}")
    if not (name or named):
        raise ValueError(f"config: {path} names no recipe; add 'name: <recipe>' or pass --recipe")
    try:
        return parse_recipe(get_recipe(name or named), as_arguments(values))
    except ValueError as exc:
        raise ValueError(f"config {path}: {exc}") from None


def yaml_problem(exc: yaml.YAMLError) -> str:
    """PyYAML's error on one line: the problem and where (PyYAML prints several lines, with the
    offending text and a caret under it)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None)
    if problem and mark is not None:  # lines and columns from 1, as an editor shows them
        return f"{problem} (line {mark.line + 1}, column {mark.column + 1})"
    return " ".join(str(exc).split())


class _Unset:
    def __repr__(self) -> str:
        return "unset"


UNSET = _Unset()


def recipe_changes(stored: dict, recipe: Recipe) -> list[str]:
    """What differs between a stored recipe (``recipe.json``) and ``recipe``, field by field in
    the recipe's order (``model.<field>`` for the model's): ``"batch_size 32 (now 8)"``.

    A field the stored recipe lacks is no change while ``recipe`` keeps its default: it was
    added to ``Recipe`` after that run started, and its default is what the run did."""
    now = json.loads(json.dumps(recipe.to_dict()))  # tuples as JSON lists, like the file
    defaults = json.loads(json.dumps(_field_defaults()))
    added = [k for k in now if k not in stored and k in defaults and now[k] == defaults[k]]
    return _differences(stored, {k: v for k, v in now.items() if k not in added})


def _field_defaults() -> dict:
    """Recipe's fields that have a default, with it."""
    defaults = {}
    for f in fields(Recipe):
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            defaults[f.name] = f.default_factory()
    return defaults


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    changes = []
    for key in [*new, *(k for k in old if k not in new)]:
        before, after = old.get(key, UNSET), new.get(key, UNSET)
        if key == "model" and not prefix and isinstance(before, dict):
            changes += _differences(before, after, "model.")
        elif before != after:
            changes.append(f"{prefix}{key} {before!r} (now {after!r})")
    return changes


RECIPES = {
    # Section 4.2: InternVL-4B, window 20, MBS keeping 5 past frames + the current one, DROID frames
    # at 448 x 252, frozen vision tower, cosine schedule from 2e-5, batch 512, one epoch (~20k
    # steps), lambda_d = 1, translation x15 and rotation x5. The history resolution is not given
    # in the paper: half the current size in each direction, rounded to the 28-pixel grid.
    "droid-pretrain": Recipe(
        name="droid-pretrain",
        preset="internvl2.5-4b",
        model={
            "views": ("exterior_1",),  # the DROID converter's name for ext1
            "current_size": (252, 448),
            "history_size": (140, 252),
            "window": 20,
            "num_frames": 6,
            "lambda_d": 1.0,
        },
        normalization="droid_scale",
        learning_rate=2e-5,
        batch_size=512,
        epochs=1.0,
        checkpoint_every=1000,
        # A 4B checkpoint is about 52 GB (float32 weights twice, AdamW's moments): all ~20 of
        # an epoch would be a terabyte. The newest to resume from, and the one before it.
        keep_last=2,
    ),
    # Section 4.3: k = 5 sequential frames in a window of 20, current 448 x 448, history
    # 224 x 224, q01/q99 normalisation, cosine schedule from 4e-5, batch 128, 20 epochs,
    # lambda_d = 0, everything but the vision encoder trained; OpenVLA's random crop (90% of
    # the area) in training and its centre crop at inference.
    "libero-finetune": Recipe(
        name="libero-finetune",
        preset="internvl2.5-4b",
        model={
            "views": ("agentview",),
            "current_size": (448, 448),
            "history_size": (224, 224),
            "window": 20,
            "num_frames": 5,
            "lambda_d": 0.0,
            "crop_area": 0.9,
        },
        normalization="bounds_q99",
        learning_rate=4e-5,
        batch_size=128,
        epochs=20.0,
    ),
    # Two CPU cores, tens of minutes: the tiny random-init model at small resolutions, front and
    # wrist views. Departures from the paper, for a model trained from scratch on 40 demos: the
    # vision tower trains (random init, nothing to preserve) and the head predicts a chunk of 8
    # actions (the demo executes 4 of them before predicting again, as ACT does).
    "demo-cpu": Recipe(
        name="demo-cpu",
        preset="tiny",
        model={
            "views": ("agentview", "robot0_eye_in_hand"),
            "current_size": (112, 112),
            "history_size": (56, 56),
            "window": 10,
            "num_frames": 3,
            "lambda_d": 0.0,
            "crop_area": 0.9,
            "chunk": 8,
            "freeze_vision": False,
        },
        normalization="bounds_q99",
        learning_rate=1e-3,
        weight_decay=0.01,
        batch_size=32,
        epochs=30.0,
        max_steps=1500,
        precision="no",
        num_workers=1,
        checkpoint_every=200,
        log_every=10,
    ),
}


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"recipe: unknown {name!r}; choose from {sorted(RECIPES)}")
    return RECIPES[name]
