"""``fourdvla demo``: why 4D-VLA exists, on one CPU box, from scripted demonstrations to
closed-loop success of two models.

The demo is MV-Bench's in-view protocol at one training seed, rendered in the fast mode: the
same recording, training and test as the pretraining experiment's two arms trained from scratch
at that seed (``experiments.pretrain``, in-view views only). Scripted-expert trajectories of one
libero_spatial task, each rendered from three of the MV-Bench rig's six training views, train
two tiny models that differ only in the spatial embedding: the single-view RGB model and the
RGB-D model with spatial vision tokens. Both are tested closed loop on held-out init states from
all six views.

One training seed is one draw: the training's randomness, and the machine's arithmetic (training
numerics differ between CPUs), decide where a seed lands, so the demo prints its draw with its
intervals and leaves claims to the experiments' seed-level tests (docs/results.md). On the same
kind of machine a run is reproducible bit for bit (the weights' sha256 in ``results.json``).

1. Record the trajectories into an episode store (reused when already there).
2. Train both models (the ``demo-cpu`` recipe with a view pool).
3. Evaluate both from the six training views.
4. Write a report folder: ``results.json`` (both arms, with 95% intervals, crash counts, the
   weights' sha256 and the machine), ``table.md``, ``mvbench_polar.png``, ``loss.png`` and one
   rollout video per arm.

Every stage resumes: the store skips recorded episodes, training continues from its latest
checkpoint, the evaluation skips finished episodes, and an arm whose results file is in the
report is not run again. A quick run has its own default folder (``outputs/demo-quick``); a run
folder trained with another recipe is refused before anything is recorded.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from fourdvla.experiments import MVBenchProtocol, mvbench, run_mvbench
from fourdvla.experiments.common import LABELS, record, store_of
from fourdvla.hardware import machine_facts
from fourdvla.train.trainer import check_recipe

SEED = 0  # the training seed: the demo is one seed of the experiments, which have several


@dataclass(frozen=True)
class DemoSettings:
    """Where the demo writes, with how many simulator processes; ``quick`` shrinks everything
    to the experiments' smoke run (two trajectories, a few training steps, short episodes)."""

    out: str = "outputs/demo"
    workers: int = 2
    quick: bool = False

    @classmethod
    def smoke(cls, **changes) -> DemoSettings:
        """The quick run, in its own folder by default: its stages would reuse the full run's."""
        return cls(**{"out": "outputs/demo-quick", **changes, "quick": True})

    def protocol(self) -> MVBenchProtocol:
        """MV-Bench in-view at one seed, in the fast render mode (no multisampling, no
        reflections): the pretraining experiment's target recording, training and test."""
        base = MVBenchProtocol.quick() if self.quick else MVBenchProtocol()
        fast = replace(base.recording, antialias=False, reflections=False)
        return replace(base, recording=fast, seeds=(SEED,), cross_views=())


def loss_plot(metrics: dict[str, Path], path: Path) -> None:
    """The training loss of each arm (``metrics``: arm -> its ``metrics.jsonl``)."""
    import matplotlib  # the sim and train extras

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for arm, lines in metrics.items():
        rows = [json.loads(line) for line in lines.read_text().splitlines() if line]
        ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label=LABELS[arm])
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss (normalised actions)")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("demo: training loss")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def intervals_overlap(a, b) -> bool:
    """Whether two (low, high) intervals share any point."""
    return a[0] <= b[1] and b[0] <= a[1]


def run_demo(settings: DemoSettings, progress: bool = True) -> dict:
    """Record, train and evaluate both arms (each stage resuming), then write the report;
    returns ``results.json``'s content."""
    start = time.perf_counter()
    protocol = settings.protocol()
    out, report = Path(settings.out), Path(settings.out) / "report"
    runs = mvbench.runs_of(protocol, (SEED,))
    for run in runs:  # before recording: a refused run should cost nothing
        check_recipe(out / "runs" / run.train_dir, run.recipe)
    store = store_of(out, protocol.recording)

    tick = time.perf_counter()
    record(protocol.recording, store, settings.workers, progress)
    record_s = time.perf_counter() - tick
    summary = run_mvbench(protocol, out, report, settings.workers, progress)

    arms = {}
    for run in runs:
        result = json.loads((report / f"{run.name}.json").read_text())
        cells = summary["arms"][run.facts["arm"]]["in_view"]
        arms[run.facts["arm"]] = {
            "successes": cells["successes"],
            "episodes": cells["episodes"],
            "pc_success": cells["pc_success"],
            "ci95": cells["ci95"],
            "per_view": cells["per_view"],
            "crashed": result["crashed"],
            "weights_sha256": result["weights_sha256"],  # the same bytes: the same model
            "train_s": result["train_s"],  # when it was trained: a resumed demo reads it back
            "eval_s": result["eval_s"],
        }
        info = json.loads((out / "eval" / run.eval_dir / "eval_info.json").read_text())
        videos = info["overall"]["video_paths"]
        if videos:
            shutil.copy(videos[0], report / f"rollout_{run.facts['arm']}.mp4")
    loss_plot(
        {r.facts["arm"]: out / "runs" / r.train_dir / "metrics.jsonl" for r in runs},
        report / "loss.png",
    )
    results = {
        "settings": asdict(settings),
        "protocol_id": summary["protocol_id"],
        "training_seed": SEED,
        "view_azimuths_deg": list(protocol.recording.pool),
        "held_out_init_states": list(protocol.evaluation.init_states),
        "arms": arms,
        "gap_points": arms["3d"]["pc_success"] - arms["rgb"]["pc_success"],
        "intervals_overlap": intervals_overlap(arms["3d"]["ci95"], arms["rgb"]["ci95"]),
        "machine": machine_facts(),
        "record_s": record_s,
        "total_s": time.perf_counter() - start,  # this call's: a resumed demo's is shorter
    }
    (report / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
