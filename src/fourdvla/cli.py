"""The ``fourdvla`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time

DTYPES = {"float32": "float32", "bfloat16": "bfloat16"}


def _smoke(args: argparse.Namespace) -> int:
    """A short end-to-end run of the streaming policy on synthetic calibrated RGB-D input."""
    import numpy as np
    import torch

    from fourdvla.model import FourDVLA
    from fourdvla.policy import FourDVLAPolicy
    from fourdvla.synthetic import synthetic_episode

    views = tuple(v for v in args.views.split(",") if v)
    start = time.perf_counter()
    model = FourDVLA.from_preset(
        args.preset,
        dtype=getattr(torch, args.dtype),
        views=views,
        window=args.window,
        num_frames=args.num_frames,
    )
    build_s = time.perf_counter() - start
    episode = synthetic_episode(steps=args.steps, size=(args.height, args.width), views=views)
    policy = FourDVLAPolicy(model)
    print(
        f"model {args.preset} ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params, "
        f"{args.dtype}) built in {build_s:.2f} s; views {', '.join(views)}; window "
        f"{args.window}, frames {args.num_frames}; input {args.height}x{args.width} RGB-D"
    )
    print(f"{'step':>4}  {'ms':>7}  {'history offsets':<18} action [dx dy dz dr dp dy g]")
    latencies, actions = [], []
    for t, observation in enumerate(episode):
        tick = time.perf_counter()
        action = policy.step(observation)
        latencies.append((time.perf_counter() - tick) * 1e3)
        actions.append(action.tolist())
        offsets = ",".join(map(str, policy.last_offsets[1:])) or "-"
        print(f"{t:>4}  {latencies[-1]:7.1f}  {offsets:<18} {np.array2string(action, precision=3)}")
    summary = {
        "preset": args.preset,
        "steps": args.steps,
        "build_s": round(build_s, 3),
        "first_step_ms": round(latencies[0], 2),
        "median_step_ms": round(float(np.median(latencies[1:] or latencies)), 2),
        "actions": actions,
    }
    print(
        f"median step {summary['median_step_ms']:.1f} ms (first step {latencies[0]:.1f} ms); "
        f"all actions finite: {bool(np.isfinite(actions).all())}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
        print(f"wrote {args.json}")
    return 0 if np.isfinite(actions).all() else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fourdvla", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    smoke = commands.add_parser(
        "smoke", help="run the policy end to end on synthetic RGB-D and print actions and timings"
    )
    smoke.add_argument("--preset", default="tiny", help="model preset (default: tiny)")
    smoke.add_argument("--steps", type=int, default=12)
    smoke.add_argument("--views", default="agentview,wrist", help="comma-separated camera names")
    smoke.add_argument("--window", type=int, default=20, help="temporal window n")
    smoke.add_argument("--num-frames", type=int, default=6, help="frames kept k, current included")
    smoke.add_argument("--height", type=int, default=240)
    smoke.add_argument("--width", type=int, default=320)
    smoke.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    smoke.add_argument("--json", help="also write the results to this JSON file")
    smoke.set_defaults(run=_smoke)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as exc:
        print(f"fourdvla {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
