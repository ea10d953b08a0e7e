"""``fourdvla experiment history``: how the model reads history, and every ablation arm (the
paper's "Exploring historical information utilization", its temporal-encoding table and the
appendix's frame-sampling, action-head and proprioception tables).

The tiny model trains on scripted-expert trajectories of four libero_spatial tasks from LIBERO's
front camera, and is tested closed loop on held-out init states of the same tasks. Every arm is
the ``demo-cpu`` recipe (MBS, window n = 10, k = 3, learnable relative temporal tokens
concatenated, MLP head, spatial tokens on) with one change. Why these tasks: history can only
matter where one frame does not tell what to do next. In every pick-and-place the expert closes
the gripper with the arm still (the frames of the pause differ only in the fingers), then lifts;
on a single frame the moment to lift, and the direction of motion anywhere, are ambiguous, and
the four tasks share the bowl and plate, so the instruction and the scene's layout must pick the
trajectory. The expert succeeds 50 of 50 times on each (``benchmarks/expert_success.py``).

The arms a claim rests on (single frame, uniform, MBS) run with every seed; the others with the
first seed, reported with their intervals and not claimed from. With ``--ablate`` the seeded
history models are also tested with their history removed (k = 1 at test time): is the history
used at all?
Outputs: one JSON per (arm, seed) run, then ``summary.json``, ``table.md`` and ``history.png``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from fourdvla.data.libero import RecordJob
from fourdvla.experiments.common import (
    SUITE,
    Evaluation,
    Run,
    Training,
    run_all,
    seeds_to_run,
)
from fourdvla.experiments.registry import Experiment, register
from fourdvla.experiments.results import (
    ADDED,
    ResultsFolder,
    crashes,
    pooled,
    seed_test,
    tests_table,
)
from fourdvla.jobs import LOCAL, Backend
from fourdvla.model import FourDVLA
from fourdvla.train import get_recipe

NO_HISTORY = "nohistory"  # the suffix of a history arm tested with k = 1


@dataclass(frozen=True)
class Arm:
    """One configuration: ``overrides`` (recipe ``key=value`` strings) over the base recipe,
    shown in ``group`` of the table beside the paper's number for it (None: not in the paper)."""

    name: str
    group: str
    overrides: tuple[str, ...] = ()
    paper: float | None = None


# The paper's numbers: samplers on LIBERO-Spatial (the appendix's sampling table), temporal codes
# (its temporal-encoding table), heads and proprioception on LIBERO-Long (its ablation table).
ARMS = (
    Arm("single", "sampler (k = 3, n = 10)", ("model.num_frames=1",), 73.8),
    Arm("uniform", "sampler (k = 3, n = 10)", ("model.sampler=uniform",)),
    Arm("mbs", "sampler (k = 3, n = 10)", (), 86.6),
    Arm("grid", "sampler (k = 3, n = 10)", ("model.sampler=grid",), 62.0),
    Arm("qformer", "sampler (k = 3, n = 10)", ("model.sampler=qformer",), 55.6),
    Arm("adaptive", "sampler (k = 3, n = 10)", ("model.sampler=adaptive",), 60.4),
    Arm("mbs_n5", "window n (MBS, k = 3)", ("model.window=5",)),
    Arm("mbs_n20", "window n (MBS, k = 3)", ("model.window=20",)),
    Arm("mbs_k2", "frames k (MBS, n = 10)", ("model.num_frames=2",)),
    Arm("mbs_k5", "frames k (MBS, n = 10)", ("model.num_frames=5",)),
    Arm("additive", "temporal code", ("model.temporal=additive",), 74.8),
    Arm("sinusoidal", "temporal code", ("model.temporal=sinusoidal",), 71.6),
    Arm("absolute", "temporal code", ("model.temporal=absolute",), 0.0),
    Arm("no_temporal", "temporal code", ("model.temporal=none",), 63.0),
    Arm("autoregressive", "action head", ("model.head=autoregressive",), 28.1),
    Arm("diffusion", "action head", ("model.head=diffusion",), 27.0),
    Arm("proprio", "proprioception", ("model.proprio=true",), 16.4),
)
# ``fourdvla experiment history-budget``: the paper's history token budget against the cheaper
# options of docs/ablations.md. At the tiny model's sizes (current 112, history 56 pixels) a
# history frame has 2 x 2 tokens and history_pool=2 leaves one, the same factor of 4 as 64 -> 16
# tokens on the 1B architecture at 224. The mbs arm is the history experiment's own (the same
# recipe and run folder), so its training and evaluation are shared, not repeated.
BUDGET_GROUP = "history budget (MBS, k = 3, n = 10)"
BUDGET_ARMS = (
    Arm("mbs", BUDGET_GROUP),
    Arm("derived", BUDGET_GROUP, ("model.history_from_current=true",)),
    Arm("pool2", BUDGET_GROUP, ("model.history_pool=2",)),
    Arm("derived_pool2", BUDGET_GROUP, ("model.history_from_current=true", "model.history_pool=2")),
)
# Where the base arm (mbs) is also a row of a group: the concat code, the MLP head, n = 10, k = 3.
BASE_ROWS = {
    "window n (MBS, k = 3)": None,
    "frames k (MBS, n = 10)": None,
    "temporal code": 75.6,
    "action head": 29.5,
    "proprioception": 29.5,
}


@dataclass(frozen=True)
class LiberoRecording:
    """The training trajectories: expert rollouts of ``tasks`` from ``init_states``, rendered at
    ``size`` x ``size`` from LIBERO's ``cameras``; ``antialias`` and ``reflections`` are the
    render mode (``LiberoEnv``), used for the evaluations too."""

    tasks: tuple[int, ...] = (0, 1, 2, 3)
    init_states: tuple[int, ...] = tuple(range(20))
    cameras: tuple[str, ...] = ("agentview",)
    size: int = 128
    antialias: bool = False
    reflections: bool = field(default=True, metadata=ADDED)

    def jobs(self, store: Path) -> list[RecordJob]:
        return [
            RecordJob(
                SUITE,
                task,
                state,
                str(store),
                cameras=self.cameras,
                height=self.size,
                width=self.size,
                antialias=self.antialias,
                reflections=self.reflections,
            )
            for task in self.tasks
            for state in self.init_states
        ]


@dataclass(frozen=True)
class HistoryProtocol:
    """The experiment, fixed before it runs: the data, the training, the test, the arms, the
    seeds, and the arms run with every seed (``seeded``; the others run with the first)."""

    recording: LiberoRecording = field(default_factory=LiberoRecording)
    training: Training = field(default_factory=Training)
    evaluation: Evaluation = field(default_factory=lambda: Evaluation(init_states=(40, 41, 42, 43)))
    arms: tuple[Arm, ...] = ARMS
    seeded: tuple[str, ...] = ("single", "uniform", "mbs")
    seeds: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self):
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names) or not set(self.seeded) <= set(names):
            raise ValueError("arms: need distinct names, and seeded arms among them")

    @classmethod
    def budget(cls) -> HistoryProtocol:
        """The history token budget's options against the paper's (``BUDGET_ARMS``), on the
        history experiment's data, training and test; the cheapest (derived_pool2) is seeded
        with mbs, as the claim that it costs no success rests on that pair."""
        return cls(arms=BUDGET_ARMS, seeded=("mbs", "derived_pool2"))

    @classmethod
    def quick(cls) -> HistoryProtocol:
        """A smoke run of a few minutes: two trajectories of one task, a few training steps, one
        short episode, the single-frame, MBS and proprioceptive arms, one seed."""
        return cls(
            recording=LiberoRecording(tasks=(0,), init_states=(0, 1)),
            training=Training(steps=4, batch_size=8, checkpoint_every=2),
            evaluation=Evaluation(init_states=(40,), max_steps=8),
            arms=tuple(a for a in ARMS if a.name in ("single", "mbs", "proprio")),
            seeded=("single", "mbs"),
            seeds=(0,),
        )

    def recipe(self, arm: Arm, seed: int):
        views = ",".join(self.recording.cameras)
        t = self.training
        return get_recipe("demo-cpu").override(
            [
                f"model.views={views}",
                *arm.overrides,
                f"seed={seed}",
                f"max_steps={t.steps}",
                f"batch_size={t.batch_size}",
                f"checkpoint_every={t.checkpoint_every}",
            ]
        )


def run_name(arm: str, seed: int) -> str:
    return f"{arm}_seed{seed}"


def without_history(model: Path) -> Path:
    """A copy of a checkpoint that reads only the current frame (k = 1; the test-time ablation)."""
    path = model.parent / f"model_{NO_HISTORY}"
    if not (path / "model.safetensors").exists():
        FourDVLA.from_pretrained(model, num_frames=1).save_pretrained(path)
    return path


def runs_of(protocol: HistoryProtocol, seeds: tuple[int, ...] | None = None) -> list[Run]:
    """Seed-major: a part-run covers every arm once before it repeats the seeded ones."""
    runs = []
    for seed in seeds_to_run(protocol, seeds):
        for arm in protocol.arms:
            if seed != protocol.seeds[0] and arm.name not in protocol.seeded:
                continue
            name = run_name(arm.name, seed)
            recipe = protocol.recipe(arm, seed)
            facts = {"arm": arm.name, "group": arm.group, "seed": seed}
            # The ablation answers "is the history used?" where a claim rests on it: the seeded
            # arms that read history (each ablation costs an evaluation).
            tested = arm.name in protocol.seeded and recipe.model["num_frames"] > 1
            ablation = {}
            if tested:
                ablated_arm = f"{arm.name}-{NO_HISTORY}"
                ablation = {"ablated": run_name(ablated_arm, seed), "ablated_arm": ablated_arm}
            runs.append(
                Run(name, recipe, None, facts, name, name, ablate=without_history, **ablation)
            )
    return runs


def run_history(
    protocol: HistoryProtocol,
    out: str | Path,
    results: str | Path,
    workers: int = 2,
    progress: bool = True,
    ablate: bool = False,
    seeds: tuple[int, ...] | None = None,
    backend: Backend = LOCAL,
) -> dict:
    """Run every (arm, seed) not yet in ``results``, of ``seeds`` only if given; then summarise
    all of them."""
    folder = ResultsFolder(results, protocol, "history")
    rewrite = partial(summarise, protocol, folder)
    run_all(
        runs_of(protocol, seeds),
        folder,
        protocol.recording,
        protocol.evaluation,
        Path(out),
        workers,
        progress,
        ablate,
        rewrite,
        backend,
    )
    return summarise(protocol, folder)


def report(protocol: HistoryProtocol, results: str | Path) -> dict:
    """Summarise the runs in ``results`` without running any (summary.json, table.md, plot)."""
    return summarise(protocol, ResultsFolder(results, protocol, "history"))


def summarise(protocol: HistoryProtocol, folder: ResultsFolder) -> dict:
    """Pool each arm (and its no-history ablation) over seeds; write summary.json, table.md and
    history.png."""
    cells = {}
    for arm in protocol.arms:
        for name in (arm.name, f"{arm.name}-{NO_HISTORY}"):
            found = [folder.load(run_name(name, s)) for s in protocol.seeds]
            results = [r for r in found if r is not None]
            if results:
                cells[name] = pooled(results, by="task")
    expected = {
        a.name: len(protocol.seeds) if a.name in protocol.seeded else 1 for a in protocol.arms
    }
    summary = {
        "experiment": "history",
        "protocol_id": folder.id,
        "complete": all(cells.get(a, {}).get("seeds") == n for a, n in expected.items()),
        "cells": cells,
        "tests": comparisons(protocol, cells),
    }
    folder.write_summary(summary, table(protocol, cells) + "\n" + tests_table(summary["tests"]))
    plot(protocol, cells, folder.root / "history.png")
    return summary


def comparisons(protocol: HistoryProtocol, cells: dict) -> dict[str, dict]:
    """The seed-level tests the claims rest on: every other seeded arm against the base arm
    (MBS), and each seeded history arm against itself with its history removed."""
    base = next((a.name for a in protocol.arms if not a.overrides), None)
    tests = {}
    for name in protocol.seeded:
        if name != base and {name, base} <= set(cells):
            tests[f"{base} - {name}"] = seed_test(cells[base], cells[name])
    for name in protocol.seeded:
        ablated = f"{name}-{NO_HISTORY}"
        if {name, ablated} <= set(cells):
            tests[f"{name} - {ablated}"] = seed_test(cells[name], cells[ablated])
    return tests


def _rows(protocol: HistoryProtocol):
    """(group, arm name, paper's number) in the table's order; the base arm heads each group it
    belongs to."""
    base = next((a for a in protocol.arms if not a.overrides), None)
    groups: dict[str, list] = {}
    for arm in protocol.arms:
        rows = groups.setdefault(arm.group, [])
        if not rows and base is not None and arm.group in BASE_ROWS:
            rows.append((base.name, BASE_ROWS[arm.group]))
        rows.append((arm.name, arm.paper))
    return [(g, name, paper) for g, rows in groups.items() for name, paper in rows]


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def table(protocol: HistoryProtocol, cells: dict) -> str:
    lines = [
        "| group | arm | success | 95% interval | seeds: mean ± sd | tasks: sd | "
        "history removed at test | crashed | paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for group, name, paper in _rows(protocol):
        c = cells.get(name)
        if c is None:
            lines.append(f"| {group} | {name} | not run | | | | | | {_percent(paper)} |")
            continue
        ablated = cells.get(f"{name}-{NO_HISTORY}")
        removed = "" if ablated is None else f"{ablated['successes']}/{ablated['episodes']}"
        lines.append(
            f"| {group} | {name} | {c['successes']}/{c['episodes']} = {c['pc_success']:.0f}% | "
            f"{c['ci95'][0]:.0f}-{c['ci95'][1]:.0f}% | {c['seed_mean']:.0f} ± "
            f"{c['seed_std']:.0f} ({c['seeds']} seed{'s' if c['seeds'] != 1 else ''}) | "
            f"{c['task_std']:.0f} | {removed} | {crashes(c)} | "
            f"{_percent(paper)} |"
        )
    return "\n".join(lines) + "\n"


def plot(protocol: HistoryProtocol, cells: dict, path: Path) -> None:
    """Success per arm with its 95% interval, grouped as the table, with the paper's number as a
    hollow marker where it has one."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _rows(protocol)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(rows)), 4.0))
    for x, (_, name, paper) in enumerate(rows):
        c = cells.get(name)
        if c is not None:
            rate = c["pc_success"]
            err = [[rate - c["ci95"][0]], [c["ci95"][1] - rate]]
            ax.errorbar([x], [rate], yerr=err, marker="o", color="C0", capsize=3)
        if paper is not None:
            ax.scatter([x], [paper], marker="D", facecolors="none", edgecolors="C3")
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([name for _, name, _ in rows], rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(-3, 103)
    ax.set_title("History arms (95% intervals; hollow diamonds: the paper)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


register(
    Experiment(
        "history",
        "history: samplers, n and k, temporal codes, heads, proprioception",
        HistoryProtocol,
        HistoryProtocol.quick,
        run_history,
        report,
        recordings="history",
        queue=20,
        ablate=True,
    )
)
register(
    Experiment(
        "history-budget",
        "cheaper history tokens against the paper's budget",
        HistoryProtocol.budget,
        HistoryProtocol.quick,
        run_history,
        report,
        recordings="history",
        ablate=True,
    )
)
