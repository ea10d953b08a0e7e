"""Action normalisation: statistics, the two recipes of the paper, and their JSON form.

An action is (..., 7) = [dx, dy, dz, droll, dpitch, dyaw, gripper] in the embodiment's units. The
gripper (0 open, 1 closed) is never normalised: the model predicts it as a logit.

- ``bounds_q99`` (fine-tuning, after OpenVLA): each of the first six dimensions is mapped from
  [q01, q99] to [-1, 1] and clipped. A dimension whose q01-q99 range is below ``min_range`` (a
  rotation axis a task never uses, say) maps to 0 and back to its centre: dividing by a tiny range
  would turn noise into full-scale targets and make training diverge.
- ``droid_scale`` (pretraining on DROID): translation times 15, rotation (Euler) times 5.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fourdvla.observation import ACTION_DIM

MODES = ("bounds_q99", "droid_scale")
GRIPPER = 6
DROID_TRANSLATION_SCALE = 15.0
DROID_ROTATION_SCALE = 5.0


@dataclass(frozen=True)
class ActionStatistics:
    """Per-dimension statistics of a set of actions (each a tuple of 7 floats)."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    min: tuple[float, ...]
    max: tuple[float, ...]
    q01: tuple[float, ...]
    q99: tuple[float, ...]
    count: int

    @classmethod
    def from_actions(cls, actions) -> ActionStatistics:
        """Statistics of (N, 7) actions (or (..., 7), flattened)."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim < 2 or a.shape[-1] != ACTION_DIM:
            raise ValueError(f"actions: must have shape (N, {ACTION_DIM}), got {a.shape}")
        a = a.reshape(-1, ACTION_DIM)
        if len(a) == 0 or not np.isfinite(a).all():
            raise ValueError("actions: need at least one action, all finite")

        def stat(values) -> tuple[float, ...]:
            return tuple(float(v) for v in values)

        return cls(
            mean=stat(a.mean(0)),
            std=stat(a.std(0)),
            min=stat(a.min(0)),
            max=stat(a.max(0)),
            q01=stat(np.quantile(a, 0.01, axis=0)),
            q99=stat(np.quantile(a, 0.99, axis=0)),
            count=len(a),
        )


@dataclass(frozen=True)
class ActionNormalizer:
    """Maps raw actions to the model's targets and back."""

    mode: str = "bounds_q99"
    stats: ActionStatistics | None = None
    min_range: float = 1e-4
    scale: tuple[float, ...] = field(
        default=(DROID_TRANSLATION_SCALE,) * 3 + (DROID_ROTATION_SCALE,) * 3
    )

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode: unknown normalisation {self.mode!r}; choose from {MODES}")
        if self.mode == "bounds_q99" and self.stats is None:
            raise ValueError("stats: bounds_q99 normalisation needs action statistics")
        if len(self.scale) != GRIPPER:
            raise ValueError(f"scale: need {GRIPPER} factors, got {len(self.scale)}")
        if self.stats is not None:
            for name in ("mean", "std", "min", "max", "q01", "q99"):
                if len(getattr(self.stats, name)) != ACTION_DIM:
                    raise ValueError(
                        f"stats.{name}: need {ACTION_DIM} values (one per action dimension)"
                    )

    def _bounds(self):
        low = np.asarray(self.stats.q01[:GRIPPER])
        high = np.asarray(self.stats.q99[:GRIPPER])
        return low, high, (high - low) >= self.min_range

    def normalize(self, actions) -> np.ndarray:
        """Raw (..., 7) actions -> model targets (..., 7) float32."""
        a = np.array(actions, dtype=np.float64)
        if a.shape[-1] != ACTION_DIM:
            raise ValueError(f"actions: last dimension must be {ACTION_DIM}, got {a.shape}")
        if self.mode == "droid_scale":
            a[..., :GRIPPER] *= np.asarray(self.scale)
        else:
            low, high, used = self._bounds()
            span = np.where(used, high - low, 1.0)
            y = np.clip(2.0 * (a[..., :GRIPPER] - low) / span - 1.0, -1.0, 1.0)
            a[..., :GRIPPER] = np.where(used, y, 0.0)
        return a.astype(np.float32)

    def unnormalize(self, targets) -> np.ndarray:
        """Model outputs (..., 7) -> raw actions (..., 7) float32 (gripper passed through)."""
        y = np.array(targets, dtype=np.float64)
        if y.shape[-1] != ACTION_DIM:
            raise ValueError(f"targets: last dimension must be {ACTION_DIM}, got {y.shape}")
        if self.mode == "droid_scale":
            y[..., :GRIPPER] /= np.asarray(self.scale)
        else:
            low, high, used = self._bounds()
            x = (np.clip(y[..., :GRIPPER], -1.0, 1.0) + 1.0) / 2.0 * (high - low) + low
            y[..., :GRIPPER] = np.where(used, x, (low + high) / 2.0)
        return y.astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "min_range": self.min_range,
            "scale": list(self.scale),
            "stats": None if self.stats is None else asdict(self.stats),
        }

    @classmethod
    def from_dict(cls, data: dict) -> ActionNormalizer:
        stats = data.get("stats")
        if stats is not None:
            stats = ActionStatistics(
                **{k: (v if k == "count" else tuple(v)) for k, v in stats.items()}
            )
        return cls(
            mode=data["mode"],
            stats=stats,
            min_range=data.get("min_range", 1e-4),
            scale=tuple(data.get("scale", cls.scale)),
        )

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> ActionNormalizer:
        return cls.from_dict(json.loads(Path(path).read_text()))
