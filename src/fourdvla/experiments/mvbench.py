"""``fourdvla experiment mvbench``: MV-Bench in-view and cross-view (the paper's MV-Bench table).

Both arms train on the six training rig views (azimuths 0, 60, 120, 270, 300, 330; each sample's
primary view one of them) in the robot's own frame, and are tested closed loop from the six
training views (in-view) and from the six test views 15 or 30 degrees away from the nearest
training view (cross-view: 15, 45, 75, 105 and 30, 90). The paper's finding: the spatial model
stays stable on unseen views; the RGB model fluctuates.

The recordings are the chaos experiment's (same ``Recording``), so the two share a store when
run into one ``--out``. Outputs: one JSON per (arm, seed) run, then ``summary.json``,
``table.md`` and ``mvbench_polar.png`` in the results folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from fourdvla.experiments.common import (
    ABLATED,
    LABELS,
    QUICK,
    Protocol,
    Run,
    run_all,
    seeds_to_run,
    spatial_ablation,
)
from fourdvla.experiments.registry import Experiment, register
from fourdvla.experiments.results import (
    ResultsFolder,
    crashes,
    pooled,
    seed_test,
    subset,
    tests_table,
)
from fourdvla.jobs import LOCAL, Backend
from fourdvla.sim.cameras import TEST_AZIMUTHS, view_name


@dataclass(frozen=True)
class MVBenchProtocol(Protocol):
    """The experiment, fixed before it runs: training views are the recording's pool, tested
    with them and the ``cross_views``."""

    cross_views: tuple[int, ...] = tuple(TEST_AZIMUTHS)
    # Seeds 3 and 4 were added after seeds 0-2 had run: three seeds could not settle the in-view
    # gap at the seed level (the seed list is not part of the protocol id; a seed is a run).
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)

    @classmethod
    def quick(cls) -> MVBenchProtocol:
        """A smoke run (``common.QUICK``, the chaos quick run's recordings), one cross view."""
        return cls(**QUICK, cross_views=(30,))

    @property
    def views(self) -> tuple[int, ...]:
        return (*self.recording.pool, *self.cross_views)


def run_name(arm: str, seed: int) -> str:
    return f"{arm}_seed{seed}"


def run_mvbench(
    protocol: MVBenchProtocol,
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
    folder = ResultsFolder(results, protocol, "mvbench")
    runs = runs_of(protocol, seeds_to_run(protocol, seeds))
    evaluation = protocol.evaluation
    rewrite = partial(summarise, protocol, folder)
    recording = protocol.recording
    run_all(
        runs, folder, recording, evaluation, Path(out), workers, progress, ablate, rewrite, backend
    )
    return summarise(protocol, folder)


def runs_of(protocol: MVBenchProtocol, seeds: tuple[int, ...]) -> list[Run]:
    """Every (arm, seed) run; the arms train in ``runs/<arm>_seed<seed>_nochaos``, where the
    chaos experiment's level 0 would not (its runs have a level in their names)."""
    runs = []
    for seed in seeds:
        for arm in protocol.arms:
            name = run_name(arm, seed)
            recipe = protocol.training.recipe(protocol.recording, arm, seed)
            facts = {"arm": arm, "seed": seed}
            train_dir, eval_dir = f"{name}_nochaos", f"mvbench_{name}"
            ablation = spatial_ablation(name, recipe)
            runs.append(Run(name, recipe, protocol.views, facts, train_dir, eval_dir, **ablation))
    return runs


def report(protocol: MVBenchProtocol, results: str | Path) -> dict:
    """Summarise the runs in ``results`` without running any (summary.json, table.md, plot)."""
    return summarise(protocol, ResultsFolder(results, protocol, "mvbench"))


def _subset(result: dict, azimuths) -> dict:
    """One run's counts restricted to some rig views."""
    return subset(result, [view_name(a) for a in azimuths])


def summarise(protocol: MVBenchProtocol, folder: ResultsFolder) -> dict:
    arms = {}
    for arm in (*protocol.arms, ABLATED):
        found = [folder.load(run_name(arm, s)) for s in protocol.seeds]
        results = [r for r in found if r is not None]
        if results:
            arms[arm] = {"in_view": pooled([_subset(r, protocol.recording.pool) for r in results])}
            if protocol.cross_views:  # none in the demo's in-view protocol
                arms[arm]["cross_view"] = pooled(
                    [_subset(r, protocol.cross_views) for r in results]
                )
    summary = {
        "experiment": "mvbench",
        "protocol_id": folder.id,
        "complete": all(
            arms.get(arm, {}).get("in_view", {}).get("seeds") == len(protocol.seeds)
            for arm in protocol.arms
        ),
        "arms": arms,
        "tests": comparisons(arms),
    }
    if {"rgb", "3d"} <= set(arms) and protocol.cross_views:
        summary["cross_view_gap_points"] = (
            arms["3d"]["cross_view"]["pc_success"] - arms["rgb"]["cross_view"]["pc_success"]
        )
    folder.write_summary(summary, table(protocol, arms) + "\n" + tests_table(summary["tests"]))
    polar(protocol, arms, folder.root / "mvbench_polar.png")
    return summary


def comparisons(arms: dict) -> dict[str, dict]:
    """The seed-level tests the experiment's claims rest on: the 3D arm against the RGB arm in
    each part, and against itself with its embedding removed."""
    tests = {}
    for part in ("in_view", "cross_view"):
        for a, b in (("3d", "rgb"), ("3d", ABLATED)):
            if part in arms.get(a, {}) and part in arms.get(b, {}):
                tests[f"{a} - {b}, {part.replace('_', '-')}"] = seed_test(
                    arms[a][part], arms[b][part]
                )
    return tests


def _cell(rates: dict, azimuth: int) -> str:
    rate = rates.get(view_name(azimuth))
    return "-" if rate is None else f"{rate:.0f}"


def _rates(cells: dict) -> dict:
    """An arm's success rate per view name, in-view and cross-view together."""
    return {v: rate for part in cells.values() for v, rate in part["per_view"].items()}


def _average(cells: dict) -> str:
    return f"**{cells['pc_success']:.0f}** ({cells['ci95'][0]:.0f}-{cells['ci95'][1]:.0f})"


def table(protocol: MVBenchProtocol, arms: dict) -> str:
    """The paper's layout: success per training view and per test view, with averages (and
    their 95% intervals)."""
    pool, cross = protocol.recording.pool, protocol.cross_views
    head = [f"{a}°" for a in pool] + ["in-view"]
    if cross:
        head += [f"{a}° (Δ{TEST_AZIMUTHS[a]})" for a in cross] + ["cross-view"]
    head.append("crashed")
    lines = ["| arm | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for arm, cells in arms.items():
        rates = _rates(cells)
        row = [_cell(rates, a) for a in pool] + [_average(cells["in_view"])]
        if cross:
            row += [_cell(rates, a) for a in cross] + [_average(cells["cross_view"])]
        row.append(crashes(cells["in_view"]) if not cross else _crashed(cells))
        lines.append(f"| {arm} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _crashed(cells: dict) -> str:
    """Crashed episodes of both parts (``n/r``: a run predates crash counting)."""
    counts = [cells[part].get("crashed") for part in ("in_view", "cross_view")]
    return "n/r" if None in counts else str(sum(counts))


def polar(protocol: MVBenchProtocol, arms: dict, path: Path) -> None:
    """Success (%) by azimuth for both arms; training views filled, test views hollow."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(projection="polar")
    for arm, cells in arms.items():
        rates = _rates(cells)
        views = sorted(protocol.views)
        theta = [np.deg2rad(a) for a in views if view_name(a) in rates]
        r = [rates[view_name(a)] for a in views if view_name(a) in rates]
        (line,) = ax.plot([*theta, theta[0]], [*r, r[0]], label=LABELS[arm], alpha=0.8)
        for a in views:
            if view_name(a) in rates:
                filled = a in protocol.recording.pool
                ax.scatter(
                    np.deg2rad(a),
                    rates[view_name(a)],
                    s=40,
                    color=line.get_color(),
                    facecolors=line.get_color() if filled else "none",
                )
    ax.set_ylim(0, 100)
    ax.set_title("MV-Bench success (%) by azimuth\n(filled: training views; hollow: test views)")
    ax.legend(loc="lower left", bbox_to_anchor=(-0.1, -0.15), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


register(
    Experiment(
        "mvbench",
        "MV-Bench: in-view and cross-view success of RGB and RGB-D spatial tokens",
        MVBenchProtocol,
        MVBenchProtocol.quick,
        run_mvbench,
        report,
        recordings="spatial",
        queue=10,
    )
)
