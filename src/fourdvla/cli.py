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


def _rig_azimuths(text: str) -> tuple[int, ...]:
    from fourdvla.sim.rig import TEST_AZIMUTHS, TRAIN_AZIMUTHS

    named = {
        "none": (),
        "train": TRAIN_AZIMUTHS,
        "test": tuple(TEST_AZIMUTHS),
        "all": (*TRAIN_AZIMUTHS, *TEST_AZIMUTHS),
    }
    return tuple(named[text]) if text in named else tuple(parse_indices(text))


def _sim_rig(args: argparse.Namespace) -> int:
    """Render every MV-Bench view with the robot base axes into one picture."""
    from pathlib import Path

    from fourdvla.sim import LiberoEnv
    from fourdvla.sim.rig import LIBERO_TABLETOP_RIG, TEST_AZIMUTHS, contact_sheet

    specs = LIBERO_TABLETOP_RIG.cameras()
    env = LiberoEnv(
        args.suite,
        args.task,
        cameras=[s.name for s in specs],
        extra_cameras=specs,
        height=args.size,
        width=args.size,
        hard_reset=False,
    )
    env.reset(args.init_state, render=False)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    visibility = contact_sheet(env, out)
    print(f"{'view':<8} {'role':<18} {'position (world, m)':<26} workspace visible")
    report = []
    for spec in specs:
        azimuth = int(spec.name[3:])
        role = f"test (+{TEST_AZIMUTHS[azimuth]} deg)" if azimuth in TEST_AZIMUTHS else "train"
        position = ", ".join(f"{v:.3f}" for v in spec.position)
        print(f"{spec.name:<8} {role:<18} ({position})  {visibility[spec.name]:.0%}")
        report.append(
            {
                "name": spec.name,
                "azimuth_deg": azimuth,
                "role": role,
                "position": list(spec.position),
                "target": list(spec.target),
                "fovy_deg": spec.fovy,
                "workspace_visible": visibility[spec.name],
            }
        )
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    env.close()
    return 0


def _sim_record(args: argparse.Namespace) -> int:
    """Record scripted-expert (or replayed) episodes with calibrated RGB-D."""
    from pathlib import Path

    import h5py

    from fourdvla.sim.record import RecordJob, record_all

    cameras = tuple(c for c in args.cameras.split(",") if c)
    jobs = []
    for task in parse_indices(args.tasks):
        for init_state in parse_indices(args.init_states):
            job = RecordJob(
                args.suite,
                task,
                init_state,
                out=args.out,
                cameras=cameras,
                rig=_rig_azimuths(args.rig),
                height=args.height,
                width=args.width,
                seed=args.seed,
            )
            if args.replay:
                source = Path(args.replay) / job.path.name
                if not source.exists():
                    raise ValueError(f"replay: no episode {source}")
                with h5py.File(source) as f:
                    job = RecordJob(**{**job.__dict__, "actions": f["actions"][:]})
            jobs.append(job)
    results = record_all(jobs, workers=args.workers)
    recorded = [r for r in results if "success" in r]
    errors = [r for r in results if "error" in r]
    skipped = sum(bool(r.get("skipped")) for r in results)
    successes = sum(r["success"] for r in recorded)
    print(
        f"recorded {len(recorded)} episodes ({successes} successful), skipped {skipped} "
        f"already present, {len(errors)} failed"
    )
    for r in errors:
        print(f"  {r['path']}: {r['error']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "record_report.json").write_text(json.dumps(results, indent=2))
    return 1 if errors else 0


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

    sim = commands.add_parser("sim", help="LIBERO with calibrated RGB-D (needs the sim extra)")
    sim_commands = sim.add_subparsers(dest="sim_command", required=True)
    rig = sim_commands.add_parser("rig", help="contact sheet of the MV-Bench camera rig")
    rig.add_argument("--suite", default="libero_spatial")
    rig.add_argument("--task", type=int, default=0)
    rig.add_argument("--init-state", type=int, default=0)
    rig.add_argument("--size", type=int, default=192, help="image height = width, pixels")
    rig.add_argument("--out", default="outputs/mvbench_rig.png")
    rig.set_defaults(run=_sim_rig)

    rec = sim_commands.add_parser("record", help="record expert or replayed episodes")
    rec.add_argument("--suite", default="libero_spatial")
    rec.add_argument("--tasks", default="0-9", help="task indices, e.g. 0-9 or 0,3")
    rec.add_argument("--init-states", default="0-49", help="init state indices, e.g. 0-49")
    rec.add_argument("--cameras", default="agentview,robot0_eye_in_hand")
    rec.add_argument(
        "--rig",
        default="none",
        help="MV-Bench views to add: none, train, test, all or azimuths like 0,15",
    )
    rec.add_argument("--height", type=int, default=128)
    rec.add_argument("--width", type=int, default=128)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--workers", type=int, default=1)
    rec.add_argument("--replay", help="folder of recorded episodes whose actions to replay")
    rec.add_argument("--out", default="outputs/episodes")
    rec.set_defaults(run=_sim_record)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as exc:
        name = " ".join(filter(None, [args.command, getattr(args, "sim_command", None)]))
        print(f"fourdvla {name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
