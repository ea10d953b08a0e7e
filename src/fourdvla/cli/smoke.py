"""``fourdvla smoke``: the policy on synthetic RGB-D, printing actions and timings."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from fourdvla.cli.args import names
from fourdvla.smoke import smoke_run


@dataclass(frozen=True)
class SmokeOptions:
    preset: str = "tiny"
    """Model preset (random init): tiny, small, or a published architecture."""
    steps: int = 12
    """Policy steps on one synthetic episode."""
    views: str = "agentview,wrist"
    """Comma-separated camera names (synthetic: agentview, wrist, front, side)."""
    window: int = 20
    """Temporal window n: frames the sampler chooses from."""
    num_frames: int = 6
    """Frames kept k, the current one included."""
    height: int = 240
    """Image height, pixels."""
    width: int = 320
    """Image width, pixels."""
    dtype: Literal["bfloat16", "float32"] = "float32"
    """The model's dtype."""
    json: str = ""
    """Also write the results to this JSON file."""


def smoke_command(args: SmokeOptions) -> int:
    """A short end-to-end run of the streaming policy on synthetic calibrated RGB-D input."""
    if args.json and not Path(args.json).resolve().parent.is_dir():  # before the run, not after
        raise ValueError(f"json: the folder of {args.json} does not exist")
    views = names(args.views)
    size = (args.height, args.width)
    run = smoke_run(args.preset, args.steps, views, args.window, args.num_frames, size, args.dtype)
    print(
        f"model {args.preset} ({run['parameters'] / 1e6:.2f} M params, "
        f"{args.dtype}) built in {run['build_s']:.2f} s; views {', '.join(views)}; window "
        f"{args.window}, frames {args.num_frames}; input {args.height}x{args.width} RGB-D"
    )
    header = "action [dx dy dz droll dpitch dyaw gripper]"
    print(f"{'step':>4}  {'ms':>7}  {'history offsets':<18} {header}")
    rows = zip(run["step_ms"], run["history_offsets"], run["actions"], strict=True)
    for t, (ms, offsets, action) in enumerate(rows):
        shown = ",".join(map(str, offsets)) or "-"
        print(f"{t:>4}  {ms:7.1f}  {shown:<18} {np.array2string(action, precision=3)}")
    finite = bool(np.isfinite(run["actions"]).all())
    print(
        f"median step {run['median_step_ms']:.1f} ms (first step {run['first_step_ms']:.1f} ms); "
        f"all actions finite: {finite}"
    )
    if args.json:
        summary = {
            "preset": args.preset,
            "steps": args.steps,
            "build_s": round(run["build_s"], 3),
            "first_step_ms": round(run["first_step_ms"], 2),
            "median_step_ms": round(run["median_step_ms"], 2),
            "actions": run["actions"].tolist(),
        }
        Path(args.json).write_text(json.dumps(summary, indent=2))
        print(f"wrote {args.json}")
    return 0 if finite else 1
