"""Named training recipes: frozen dataclasses a user picks by name and overrides by field.

``droid-pretrain`` and ``libero-finetune`` carry the paper's hyperparameters (sections 4.2-4.3);
``demo-cpu`` is the small recipe the demo trains on two CPU cores. ``Recipe.override`` takes
``key=value`` strings from the command line: a recipe field, or ``model.<field>`` for a
FourDVLAConfig field (e.g. ``model.spatial=false``, ``model.views=agentview,robot0_eye_in_hand``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields

from fourdvla.data.chaos import FrameChaos
from fourdvla.model.configuration import FourDVLAConfig


@dataclass(frozen=True)
class Recipe:
    """How to train a 4D-VLA.

    Attributes:
        name: the recipe's name.
        preset: model architecture (random init) when ``init_from`` is empty.
        init_from: a local InternVL checkpoint folder (transformers format: real VLM weights) or a
            fourdvla checkpoint folder (``config.json`` with ``internvl``) to start from.
        model: FourDVLAConfig fields for the model (views, resolutions, window, k, lambda_d, ...);
            with a fourdvla ``init_from`` they are applied over the checkpoint's config, and a
            part they resize (the head's ``chunk``, the temporal table's ``window``) starts
            afresh, named in the log.
        normalization: "bounds_q99" (fine-tuning) or "droid_scale" (pretraining).
        learning_rate / weight_decay / warmup_ratio: AdamW and the cosine schedule's warm-up
            (a fraction of the total steps).
        batch_size: global batch (all processes and accumulation steps together).
        grad_accumulation: micro-batches per optimizer step.
        epochs / max_steps: length; max_steps, when set, wins.
        precision: "bf16" (autocast where the hardware has it) or "no".
        augment: the random-crop augmentation.
        view_pool: cameras any of which feeds the model's primary view in training (each one an
            episode has is a source of samples; MV-Bench's six training views); () = the
            primary view's own camera.
        chaos_rotation_deg / chaos_translation_m: coordinate-system chaos (the appendix): each
            (episode, camera) source gets a robot frame turned about z by up to this many degrees
            and moved by up to this many metres per axis (``fourdvla.data.chaos``); 0 = none.
        num_workers: DataLoader worker processes per training process.
        checkpoint_every / log_every: in optimizer steps.
        max_grad_norm: gradient clipping.
        gradient_checkpointing: recompute the language model's and the vision tower's layer
            activations in the backward pass (less memory, about a third more compute).
        seed: everything random (init, data order, augmentation) derives from it.
    """

    name: str
    preset: str = "tiny"
    init_from: str = ""
    model: dict = field(default_factory=dict)
    normalization: str = "bounds_q99"
    learning_rate: float = 4e-5
    weight_decay: float = 0.0
    warmup_ratio: float = 0.03
    batch_size: int = 128
    grad_accumulation: int = 1
    epochs: float = 20.0
    max_steps: int = 0
    precision: str = "bf16"
    augment: bool = True
    view_pool: tuple[str, ...] = ()
    chaos_rotation_deg: float = 0.0
    chaos_translation_m: float = 0.0
    num_workers: int = 4
    checkpoint_every: int = 1000
    log_every: int = 10
    max_grad_norm: float = 1.0
    gradient_checkpointing: bool = False
    seed: int = 0

    def __post_init__(self):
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
        for name in ("max_steps", "num_workers", "weight_decay"):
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
        known = {f.name for f in fields(FourDVLAConfig)} - {"internvl", "backbone"}
        unknown = set(self.model) - known
        if unknown:
            raise ValueError(f"model: unknown FourDVLAConfig fields {sorted(unknown)}")

    def override(self, assignments: list[str]) -> Recipe:
        """A copy with ``key=value`` assignments applied (values parsed by the field's type)."""
        changes: dict = {}
        model = dict(self.model)
        own = {f.name: f for f in fields(self)}
        model_fields = {f.name: f for f in fields(FourDVLAConfig)}
        for item in assignments:
            key, sep, text = item.partition("=")
            if not sep:
                raise ValueError(f"override: {item!r} is not key=value")
            if key.startswith("model."):
                name = key.removeprefix("model.")
                if name not in model_fields or name in ("internvl", "backbone"):
                    raise ValueError(f"override: FourDVLAConfig has no field {name!r}")
                model[name] = _parse(text, model_fields[name].type, model_fields[name].default)
            elif key in own and key not in ("name", "model"):
                changes[key] = _parse(text, own[key].type, own[key].default)
            else:
                raise ValueError(f"override: recipe {self.name!r} has no field {key!r}")
        return dataclasses.replace(self, model=model, **changes)

    def model_config(self) -> FourDVLAConfig:
        return FourDVLAConfig.from_preset(self.preset, **self.model)

    def chaos(self) -> FrameChaos | None:
        """The recipe's coordinate-system chaos, seeded by the recipe (None without)."""
        if not (self.chaos_rotation_deg or self.chaos_translation_m):
            return None
        return FrameChaos(self.chaos_rotation_deg, self.chaos_translation_m, self.seed)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _parse(text: str, annotation, default):
    kind = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
    if "bool" in kind:
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(f"override: {text!r} is not a boolean")
        return text.lower() in ("true", "1", "yes")
    if "tuple" in kind:
        parts = [p for p in text.split(",") if p]
        if isinstance(default, tuple) and default and isinstance(default[0], int):
            return tuple(int(p) for p in parts)
        return tuple(parts)
    if "int" in kind and "float" not in kind:
        return int(text)
    if "float" in kind:
        return float(text)
    if "dict" in kind:
        return json.loads(text)
    return text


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
