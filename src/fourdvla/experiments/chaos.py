"""``fourdvla experiment chaos``: coordinate-system chaos (the paper's appendix).

One libero_spatial task's expert trajectories, each seen from some of the pool's rig views; each
(trajectory, view) pair gets its own random robot frame (``fourdvla.data.chaos``): a z rotation
drawn uniformly within the level's magnitude (levels 0-3: 0, 15, 30, 90 degrees) and a
translation within 0.5 m per axis, at every level. The transform changes the action labels and
the camera poses, never the images. Two arms, the same in all else: the single-view RGB model
(no spatial embedding) and the RGB-D model with spatial vision tokens, each trained at each level
with several seeds and tested closed loop without chaos from the pool's views. The paper's
finding: both do well at level 0 (3D better, with less spread over views); as chaos rises the RGB
model drops sharply and the 3D model holds.

Outputs: one JSON per (arm, level, seed) run in the results folder, then ``summary.json``,
``table.md`` and ``chaos.png`` there.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

from fourdvla.experiments.common import (
    ABLATED,
    LABELS,
    QUICK,
    Protocol,
    Run,
    Training,
    run_all,
    seeds_to_run,
    shown_arms,
    spatial_ablation,
)
from fourdvla.experiments.registry import Experiment, register
from fourdvla.experiments.results import (
    ResultsFolder,
    crashes,
    pooled,
    seed_test,
    tests_table,
)
from fourdvla.jobs import LOCAL, Backend


@dataclass(frozen=True)
class ChaosProtocol(Protocol):
    """The experiment, fixed before it runs. ``levels`` are rotation magnitudes in degrees;
    ``translation_m`` bounds the translation at every level."""

    levels: tuple[float, ...] = (0.0, 15.0, 30.0, 90.0)
    translation_m: float = 0.5

    @classmethod
    def quick(cls) -> ChaosProtocol:
        """A smoke run of a few minutes (``common.QUICK``) at levels 0 and 90."""
        return cls(**QUICK, levels=(0.0, 90.0))

    @classmethod
    def long(cls) -> ChaosProtocol:
        """``fourdvla experiment chaos-long``: the same experiment trained for 3000 steps, not
        1000, at two levels: no rotation and ±90 degrees (runs named level0 and level1).
        Registered after the frame-tracking probe found the 3D model reading its frame from its
        points only after 1000 steps (docs/results.md); its levels were cut to these two after
        one of its runs, to fit the budget beside the pretraining experiment."""
        return cls(training=Training(steps=3000), levels=(0.0, 90.0))

    def run_dir(self, name: str) -> str:
        """The run and evaluation folder of a run: its name, with the step count for a variant
        trained longer than the default (``long``), which shares the default's recordings and
        so its ``out`` folder, and must not resume the default's runs."""
        steps = self.training.steps
        return name if steps <= Training().steps else f"{name}_steps{steps}"


def run_name(arm: str, level: int, seed: int) -> str:
    return f"{arm}_level{level}_seed{seed}"


def run_chaos(
    protocol: ChaosProtocol,
    out: str | Path,
    results: str | Path,
    workers: int = 2,
    progress: bool = True,
    ablate: bool = False,
    seeds: tuple[int, ...] | None = None,
    backend: Backend = LOCAL,
) -> dict:
    """Run every (arm, level, seed) not yet in ``results`` (recordings, runs and evaluations go
    under ``out``; ``workers`` simulator processes), of ``seeds`` only if given; then summarise
    all of them."""
    folder = ResultsFolder(results, protocol, "chaos")
    runs = []
    for seed in seeds_to_run(protocol, seeds):  # seed-major: a part-run covers every level
        for level, degrees in enumerate(protocol.levels):
            for arm in protocol.arms:
                name = run_name(arm, level, seed)
                recipe = protocol.training.recipe(
                    protocol.recording, arm, seed, degrees, protocol.translation_m
                )
                facts = {"arm": arm, "level": level, "rotation_deg": degrees, "seed": seed}
                pool = protocol.recording.pool
                folder_name = protocol.run_dir(name)
                ablation = spatial_ablation(name, recipe)
                runs.append(Run(name, recipe, pool, facts, folder_name, folder_name, **ablation))
    evaluation = protocol.evaluation
    rewrite = partial(summarise, protocol, folder)
    recording = protocol.recording
    run_all(
        runs, folder, recording, evaluation, Path(out), workers, progress, ablate, rewrite, backend
    )
    return summarise(protocol, folder)


def report(protocol: ChaosProtocol, results: str | Path) -> dict:
    """Summarise the runs in ``results`` without running any (summary.json, table.md, plot)."""
    return summarise(protocol, ResultsFolder(results, protocol, "chaos"))


def summarise(protocol: ChaosProtocol, folder: ResultsFolder) -> dict:
    """Pool each (arm, level) over seeds; write summary.json, table.md and chaos.png."""
    cells = {}
    for arm in (*protocol.arms, ABLATED):
        for level in range(len(protocol.levels)):
            found = [folder.load(run_name(arm, level, s)) for s in protocol.seeds]
            results = [r for r in found if r is not None]
            if results:
                cells[f"{arm}/{level}"] = {
                    "arm": arm,
                    "level": level,
                    "rotation_deg": protocol.levels[level],
                    **pooled(results),
                }
    summary = {
        "experiment": "chaos",
        "protocol_id": folder.id,
        "complete": all(
            cells.get(f"{arm}/{level}", {}).get("seeds") == len(protocol.seeds)
            for arm in protocol.arms
            for level in range(len(protocol.levels))
        ),
        "cells": cells,
        "tests": comparisons(protocol, cells),
    }
    folder.write_summary(summary, table(protocol, cells) + "\n" + tests_table(summary["tests"]))
    plot(protocol, cells, folder.root / "chaos.png")
    return summary


def comparisons(protocol: ChaosProtocol, cells: dict) -> dict[str, dict]:
    """The seed-level tests at each level: the 3D arm against the RGB arm, and against itself
    with its embedding removed."""
    tests = {}
    for level, degrees in enumerate(protocol.levels):
        for a, b in (("3d", "rgb"), ("3d", ABLATED)):
            if f"{a}/{level}" in cells and f"{b}/{level}" in cells:
                name = f"level {level} (±{degrees:g}°): {a} - {b}"
                tests[name] = seed_test(cells[f"{a}/{level}"], cells[f"{b}/{level}"])
    return tests


def table(protocol: ChaosProtocol, cells: dict) -> str:
    lines = [
        "| level (z rotation) | arm | success | 95% interval | seeds: mean ± sd | views: sd | "
        "crashed |",
        "|---|---|---|---|---|---|---|",
    ]
    for level, degrees in enumerate(protocol.levels):
        for arm in shown_arms(protocol.arms, cells):
            c = cells.get(f"{arm}/{level}")
            if c is None:
                lines.append(f"| {level} (±{degrees:g}°) | {arm} | not run | | | | |")
                continue
            lines.append(
                f"| {level} (±{degrees:g}°) | {arm} | {c['successes']}/{c['episodes']} = "
                f"{c['pc_success']:.0f}% | {c['ci95'][0]:.0f}-{c['ci95'][1]:.0f}% | "
                f"{c['seed_mean']:.0f} ± {c['seed_std']:.0f} ({c['seeds']} seed"
                f"{'s' if c['seeds'] != 1 else ''}) | "
                f"{c['view_std']:.0f} | {crashes(c)} |"
            )
    return "\n".join(lines) + "\n"


def plot(protocol: ChaosProtocol, cells: dict, path: Path) -> None:
    """Success against chaos level for both arms: pooled rate with its 95% interval, and each
    view's rate as faint points (the paper's figure shows the spread over viewpoints)."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    arms = shown_arms(protocol.arms, cells)
    for i, arm in enumerate(arms):
        found = [(lvl, cells.get(f"{arm}/{lvl}")) for lvl in range(len(protocol.levels))]
        found = [(lvl, c) for lvl, c in found if c is not None]
        if not found:
            continue
        x = [lvl + (i - (len(arms) - 1) / 2) * 0.08 for lvl, _ in found]
        rate = [c["pc_success"] for _, c in found]
        err = [
            [r - c["ci95"][0] for r, (_, c) in zip(rate, found, strict=True)],
            [c["ci95"][1] - r for r, (_, c) in zip(rate, found, strict=True)],
        ]
        line = ax.errorbar(x, rate, yerr=err, marker="o", capsize=3, label=LABELS[arm])
        for xi, (_, c) in zip(x, found, strict=True):
            views = list(c["per_view"].values())
            ax.scatter([xi] * len(views), views, s=10, alpha=0.35, color=line[0].get_color())
    ax.set_xticks(range(len(protocol.levels)))
    ax.set_xticklabels([f"{lvl}\n±{d:g}°" for lvl, d in enumerate(protocol.levels)])
    ax.set_xlabel("chaos level (z rotation of the robot frame in training)")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=8)
    ax.set_title("Coordinate-system chaos (95% intervals; dots: views)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


register(
    Experiment(
        "chaos",
        "coordinate-system chaos: RGB against RGB-D spatial tokens at four chaos levels",
        ChaosProtocol,
        ChaosProtocol.quick,
        run_chaos,
        report,
        recordings="spatial",
        ablate=True,
    )
)
register(
    Experiment(
        "chaos-long",
        "coordinate-system chaos trained 3000 steps, at 0 and ±90 degrees",
        ChaosProtocol.long,
        ChaosProtocol.quick,
        run_chaos,
        report,
        recordings="spatial",
        queue=40,
        ablate=True,
    )
)
