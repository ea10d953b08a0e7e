"""Reading argument values: index lists, comma-separated names, MV-Bench rig views."""

from __future__ import annotations

from typing import Literal

from fourdvla.sim.cameras import TEST_AZIMUTHS, TRAIN_AZIMUTHS
from fourdvla.sim.env import RENDER_MODES

# fourdvla.sim.env.RENDER_MODES' names, as the options' type (a test keeps the two equal).
RenderName = Literal["libero", "no-msaa", "fast"]

RIG_VIEWS = {
    "none": (),
    "train": TRAIN_AZIMUTHS,
    "test": tuple(TEST_AZIMUTHS),
    "all": (*TRAIN_AZIMUTHS, *TEST_AZIMUTHS),
}


def render_flags(mode: str) -> dict[str, bool]:
    """``--render``'s mode as ``LiberoEnv``'s keywords (antialias, reflections)."""
    antialias, reflections = RENDER_MODES[mode]
    return {"antialias": antialias, "reflections": reflections}


def parse_indices(text: str) -> list[int]:
    """ "0-9,12" -> [0, 1, ..., 9, 12]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        low, _, high = part.partition("-")
        try:
            out += list(range(int(low), int(high or low) + 1))
        except ValueError:
            raise ValueError(f"indices: cannot read {text!r}; use e.g. 0-9,12") from None
    return out


def names(text: str) -> tuple[str, ...]:
    """ "agentview,wrist" -> ("agentview", "wrist")."""
    return tuple(name for name in text.split(",") if name)


def rig_azimuths(text: str) -> tuple[int, ...]:
    """A named set of rig views (none, train, test, all) or a list of azimuths like 0,15."""
    return tuple(RIG_VIEWS[text]) if text in RIG_VIEWS else tuple(parse_indices(text))


def recording(args) -> dict:
    """The options ``sim record`` and ``data libero-render`` share: what to render, how large,
    and whether to keep episodes that fail the task."""
    return {
        "cameras": names(args.cameras),
        "rig": rig_azimuths(args.rig),
        "height": args.height,
        "width": args.width,
        "keep_failed": args.keep_failed,
    }
