"""``fourdvla sim rig | record``: the MV-Bench rig's contact sheet, recording episodes."""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

from fourdvla.cli.args import backend, parse_indices, recording, render_flags
from fourdvla.data.libero import RecordJob, record_all
from fourdvla.data.store import EpisodeStore
from fourdvla.sim.rig import rig_report


def rig_command(args: argparse.Namespace) -> int:
    """Render every MV-Bench view with the robot base axes into one picture."""
    out = Path(args.out)
    report = rig_report(args.suite, args.task, args.init_state, args.size, out)
    print(f"{'view':<8} {'role':<18} {'position (world, m)':<26} workspace visible")
    for view in report:
        position = ", ".join(f"{v:.3f}" for v in view["position"])
        print(f"{view['name']:<8} {view['role']:<18} ({position})  {view['workspace_visible']:.0%}")
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def record_summary(results: list[dict]) -> str:
    """One line for ``record_all``'s rows; failed expert rollouts are dropped, not recorded."""
    count = Counter(r["status"] for r in results)
    successes = sum(r["success"] for r in results if r["status"] == "written")
    return (
        f"recorded {count['written']} episodes ({successes} successful), dropped "
        f"{count['skipped']} failed expert rollouts, skipped {count['present']} already present, "
        f"{count['failed']} failed"
    )


def record_jobs(args: argparse.Namespace) -> list[RecordJob]:
    """The ``RecordJob`` of every episode ``sim record``'s arguments ask for."""
    replay = EpisodeStore(args.replay) if args.replay else None
    options = recording(args)
    jobs = []
    for task in parse_indices(args.tasks):
        for init_state in parse_indices(args.init_states):
            job = RecordJob(
                args.suite,
                task,
                init_state,
                out=args.out,
                seed=args.seed,
                **render_flags(args.render),
                **options,
            )
            if replay is not None:
                if job.name not in replay:
                    raise ValueError(f"replay: {args.replay} has no episode {job.name}")
                with replay.open(job.name) as reader:
                    job = RecordJob(**{**job.__dict__, "actions": reader.actions})
            jobs.append(job)
    return jobs


def record_command(args: argparse.Namespace) -> int:
    """Record scripted-expert (or replayed) episodes with calibrated RGB-D."""
    results = record_all(record_jobs(args), workers=args.workers, backend=backend(args))
    print(record_summary(results))
    errors = [r for r in results if r["status"] == "failed"]
    for r in errors:
        print(f"  {r['name']}: {r['reason']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "record_report.json").write_text(json.dumps(results, indent=2))
    return 1 if errors else 0
