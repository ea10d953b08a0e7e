"""``fourdvla sim rig | record``: the MV-Bench rig's contact sheet, recording episodes."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from fourdvla.cli.args import RenderName, Workers, backend, parse_indices, recording, render_flags
from fourdvla.data.libero import RecordJob, record_all
from fourdvla.data.store import EpisodeStore
from fourdvla.sim.rig import rig_report


@dataclass(frozen=True)
class RigOptions:
    suite: str = "libero_spatial"
    """The LIBERO suite whose scene the rig is drawn in."""
    task: int = 0
    """Task index in the suite."""
    init_state: int = 0
    """Init state index of the task."""
    size: int = 192
    """Image height = width of each view, pixels."""
    out: str = "outputs/mvbench_rig.png"
    """The contact sheet; its JSON report goes beside it."""


@dataclass(frozen=True)
class RecordOptions:
    suite: str = "libero_spatial"
    """LIBERO suite: libero_spatial, libero_object, libero_goal, libero_10, libero_90."""
    tasks: str = "0-9"
    """Task indices, e.g. 0-9 or 0,3."""
    init_states: str = "0-49"
    """Init state indices, e.g. 0-49."""
    cameras: str = "agentview,robot0_eye_in_hand"
    """Comma-separated LIBERO cameras to render."""
    rig: str = "none"
    """MV-Bench views to add: none, train, test, all, or azimuths like 0,15."""
    height: int = 128
    """Image height, pixels."""
    width: int = 128
    """Image width, pixels."""
    seed: int = 0
    """The simulator's seed at each reset."""
    workers: int = 1
    """Simulator processes (0: this one)."""
    replay: str = ""
    """Episode store whose episodes' actions to replay instead of running the expert."""
    keep_failed: bool = False
    """Also store expert rollouts that fail the task."""
    out: str = "outputs/episodes"
    """The episode store to write into."""
    render: RenderName = "libero"
    """Render mode: libero (LIBERO's look), no-msaa (without multisampling), fast (without
    multisampling or reflections: about 2.5x faster on software GL, exact depth)."""
    pool: Annotated[Workers, tyro.conf.arg(name="")] = field(default_factory=Workers)


def rig_command(args: RigOptions) -> int:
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


def record_jobs(args: RecordOptions) -> list[RecordJob]:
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


def record_command(args: RecordOptions) -> int:
    """Record scripted-expert (or replayed) episodes with calibrated RGB-D."""
    results = record_all(record_jobs(args), workers=args.workers, backend=backend(args))
    print(record_summary(results))
    errors = [r for r in results if r["status"] == "failed"]
    for r in errors:
        print(f"  {r['name']}: {r['reason']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "record_report.json").write_text(json.dumps(results, indent=2))
    return 1 if errors else 0
