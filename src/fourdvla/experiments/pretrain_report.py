"""The pretraining experiment's report: each arm's success by offset from the training views,
pooled over seeds with exact intervals, the seed-level tests of the goals set before any run,
the dose-response plot of the four arms, the pretraining loss curves of both models, and each
fine-tuned run's mean loss over its first and last 100 steps (where a pretrained arm's
fine-tuning starts and ends beside the same arm's from scratch).

The goals (fixed with the protocol; an unmet goal is reported as such):

1. pretraining + 3D above 3D from scratch in-view, seed-level p < 0.05;
2. pretraining + 3D above pretraining + RGB in-view and cross-view (seed-level p < 0.05);
3. cross-view, the pretrained 3D model at least 25% and at least 10 points above the
   pretrained RGB model;
4. the paper's ordering in-view: pretraining + 3D > 3D from scratch > neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fourdvla.experiments.common import ARMS
from fourdvla.experiments.results import (
    ResultsFolder,
    crashes,
    pooled,
    seed_test,
    subset,
    tests_table,
)

if TYPE_CHECKING:  # the protocol's module runs the experiment with this one's report
    from fourdvla.experiments.pretrain import PretrainProtocol

INITS = ("scratch", "pretrained")  # fine-tuned from: the architecture's init, the pretraining
LABELS = {
    "scratch-rgb": "RGB from scratch (neither)",
    "scratch-3d": "RGB-D spatial tokens from scratch (3D only)",
    "pretrained-rgb": "RGB pretrained",
    "pretrained-3d": "RGB-D spatial tokens pretrained (pretraining + 3D)",
}
ALPHA = 0.05


def report(protocol: PretrainProtocol, results: str | Path) -> dict:
    """Summarise the runs in ``results`` without running any."""
    return summarise(protocol, ResultsFolder(results, protocol, "pretrain"))


def finished_arms(protocol: PretrainProtocol, folder: ResultsFolder, demos: int) -> dict:
    """arm ("scratch-rgb", ...) -> the results of its finished seeds, for arms with any."""
    out = {}
    for init in INITS:
        for arm in ARMS:
            found = [folder.load(protocol.run_name(init, arm, demos, s)) for s in protocol.seeds]
            if runs := [r for r in found if r is not None]:
                out[f"{init}-{arm}"] = runs
    return out


def arm_cells(protocol: PretrainProtocol, arms: dict) -> dict:
    """arm -> {"offset<d>": pooled cell, "in_view", "cross_view"} over the ``finished_arms``."""
    groups = protocol.view_groups()
    cross = [v for d, names in groups.items() if d >= 15 for v in names]
    cells = {}
    for name, runs in arms.items():
        cell = {
            f"offset{d}": pooled([subset(r, names) for r in runs]) for d, names in groups.items()
        }
        cell["in_view"] = cell["offset0"]
        if cross:
            cell["cross_view"] = pooled([subset(r, cross) for r in runs])
        cells[name] = cell
    return cells


def goals(cells: dict) -> dict[str, dict]:
    """The goals' tests and whether each is met (None: an arm it needs has not run)."""

    def test(a, b, part):
        if a in cells and b in cells and part in cells[a]:
            return seed_test(cells[a][part], cells[b][part])
        return None

    def above(t):
        """Seed-level: the difference positive and Welch's p below ALPHA. Not above when the
        difference is not positive, whatever the spread (every seed of both arms at 0, say);
        None (untestable) when it is but Welch's test is undefined (one seed a side, or no
        spread in either arm)."""
        if t["difference_points"] <= 0:
            return False
        if t["welch_p"] is None:
            return None
        return t["welch_p"] < ALPHA

    out = {}
    t1 = test("pretrained-3d", "scratch-3d", "in_view")
    out["1 pretraining + 3D above 3D from scratch, in-view"] = {
        "test": t1,
        "met": above(t1) if t1 else None,
    }
    t2 = [test("pretrained-3d", "pretrained-rgb", part) for part in ("in_view", "cross_view")]
    verdicts = [None if t is None else above(t) for t in t2]
    met2 = None if None in verdicts else all(verdicts)
    out["2 pretraining + 3D above pretraining + RGB, in-view and cross-view"] = {
        "tests": t2,
        "met": met2,
    }
    if {"pretrained-3d", "pretrained-rgb"} <= set(cells) and "cross_view" in cells["pretrained-3d"]:
        a = cells["pretrained-3d"]["cross_view"]["pc_success"]
        b = cells["pretrained-rgb"]["cross_view"]["pc_success"]
        out["3 cross-view: pretrained 3D >= 25% and >= 10 points above pretrained RGB"] = {
            "pretrained_3d": a,
            "pretrained_rgb": b,
            "met": a >= 25 and a - b >= 10,
        }
    order = ("pretrained-3d", "scratch-3d", "scratch-rgb")
    if set(order) <= set(cells):
        rates = [cells[name]["in_view"]["seed_mean"] for name in order]
        out["4 ordering in-view: pretraining + 3D > 3D only > neither"] = {
            "seed_means": dict(zip(order, rates, strict=True)),
            "met": rates[0] > rates[1] > rates[2],
        }
    return out


def comparisons(cells: dict) -> dict[str, dict]:
    """Every pair the goals and the paper's table compare, in-view and cross-view."""
    pairs = (
        ("pretrained-3d", "scratch-3d"),
        ("pretrained-3d", "pretrained-rgb"),
        ("scratch-3d", "scratch-rgb"),
        ("pretrained-rgb", "scratch-rgb"),
    )
    tests = {}
    for part in ("in_view", "cross_view"):
        for a, b in pairs:
            if a in cells and b in cells and part in cells[a]:
                tests[f"{a} - {b}, {part.replace('_', '-')}"] = seed_test(
                    cells[a][part], cells[b][part]
                )
    return tests


WINDOW = 100  # steps a loss is averaged over: a logged step's loss is one batch's


def loss_windows(curve: dict) -> tuple[float, float]:
    """The mean logged loss of a run's first ``WINDOW`` steps and of its last ``WINDOW`` (steps
    count from 1; a run shorter than that has one window)."""
    step, loss = np.asarray(curve["step"]), np.asarray(curve["loss"])
    first = loss[step <= WINDOW]
    last = loss[step > step.max() - WINDOW]
    return float(first.mean()), float(last.mean())


def finetuning_losses(arms: dict) -> dict:
    """arm -> each finished seed's (first, last) ``loss_windows`` of its fine-tuning."""
    return {
        name: {str(r["seed"]): loss_windows(r["losses"]) for r in runs}
        for name, runs in arms.items()
    }


def finished_pretrainings(protocol: PretrainProtocol, folder: ResultsFolder) -> dict:
    """arm ("rgb", "3d") -> the results of its finished pretraining seeds."""
    found = {
        arm: [folder.load(protocol.pretrain_name(arm, s)) for s in protocol.seeds] for arm in ARMS
    }
    return {arm: [r for r in runs if r is not None] for arm, runs in found.items()}


def pretraining_losses(pretrainings: dict) -> dict:
    """arm -> each finished seed's pretraining loss curve."""
    return {arm: {str(r["seed"]): r["losses"] for r in runs} for arm, runs in pretrainings.items()}


def run_hours(pretrainings: dict, finished: dict) -> dict:
    """stage -> {"runs", "hours"}: the wall time the finished runs record (``train_s``, and
    ``eval_s`` for the tests), summed, to set beside the plan's CPU-hours (the runs went two at a
    time on two cores, each holding about one)."""
    tuned = [r for arms in finished.values() for runs in arms.values() for r in runs]
    stages = {
        "pretraining": [r["train_s"] for runs in pretrainings.values() for r in runs],
        "fine-tuning": [r["train_s"] for r in tuned],
        "test": [r["eval_s"] for r in tuned],
    }
    return {stage: {"runs": len(t), "hours": sum(t) / 3600} for stage, t in stages.items()}


def summarise(protocol: PretrainProtocol, folder: ResultsFolder) -> dict:
    """summary.json, table.md and the two plots from every finished run."""
    finished = {demos: finished_arms(protocol, folder, demos) for demos in protocol.demos}
    by_demos = {demos: arm_cells(protocol, arms) for demos, arms in finished.items()}
    pretrainings = finished_pretrainings(protocol, folder)
    losses = pretraining_losses(pretrainings)
    summary = {
        "experiment": "pretrain",
        "protocol_id": folder.id,
        "complete": all(
            cells.get(f"{i}-{a}", {}).get("in_view", {}).get("seeds") == len(protocol.seeds)
            for cells in by_demos.values()
            for i in INITS
            for a in ARMS
        ),
        "view_groups": {str(d): list(v) for d, v in protocol.view_groups().items()},
        "demos": {
            str(d): {
                "arms": cells,
                "tests": comparisons(cells),
                "goals": goals(cells),
                "finetuning_loss": finetuning_losses(finished[d]),
            }
            for d, cells in by_demos.items()
        },
        "pretraining_loss_last_100": {
            arm: {seed: loss_windows(curve)[1] for seed, curve in curves.items()}
            for arm, curves in losses.items()
        },
        "run_hours": run_hours(pretrainings, finished),
    }
    folder.write_summary(summary, table(protocol, summary))
    dose_plot(protocol, by_demos, folder.root / "dose_response.png")
    loss_plot(losses, folder.root / "pretraining_loss.png")
    return summary


def table(protocol: PretrainProtocol, summary: dict) -> str:
    offsets = list(protocol.view_groups())
    head = [f"{d}°" if d else "in-view (0°)" for d in offsets] + ["cross-view (15°, 30°)"]
    lines = []
    for demos, part in summary["demos"].items():
        lines += [
            f"### Fine-tuned on {demos} target demonstrations",
            "",
            "| arm | " + " | ".join(head) + " | seeds | crashed |",
            "|---" * (len(head) + 3) + "|",
        ]
        for name, cell in part["arms"].items():
            row = []
            for key in [f"offset{d}" for d in offsets] + ["cross_view"]:
                c = cell.get(key)
                row.append(
                    "-"
                    if c is None
                    else f"{c['successes']}/{c['episodes']} = {c['pc_success']:.0f}% "
                    f"({c['ci95'][0]:.0f}-{c['ci95'][1]:.0f})"
                )
            seeds = cell["in_view"]["seeds"]
            lines.append(
                f"| {name} | " + " | ".join(row) + f" | {seeds} | {crashes(cell['in_view'])} |"
            )
        lines += ["", tests_table(part["tests"]), "Goals (set before any run):", ""]
        so_far = "" if summary["complete"] else " so far"  # a verdict on the seeds now in
        for goal, result in part["goals"].items():
            met = {True: f"met{so_far}", False: f"not met{so_far}", None: "not yet testable"}[
                result["met"]
            ]
            lines.append(f"- {goal}: **{met}**")
        windows = part["finetuning_loss"]
        lines += [
            "",
            f"Fine-tuning loss, mean of the first {WINDOW} steps -> of the last {WINDOW}, per "
            "seed: "
            + "; ".join(
                f"{name} " + ", ".join(f"{a:.2f} -> {b:.2f}" for a, b in seeds.values())
                for name, seeds in windows.items()
            ),
            "",
        ]
    finals = summary["pretraining_loss_last_100"]
    lines.append(
        f"Pretraining loss, mean of the last {WINDOW} steps, per seed: "
        + "; ".join(
            f"{arm} " + ", ".join(f"{v:.3f}" for v in seeds.values())
            for arm, seeds in finals.items()
            if seeds
        )
    )
    hours = summary["run_hours"]
    lines += [
        "",
        "Run time (the results files' `train_s`, and `eval_s` for the tests): "
        + "; ".join(
            f"{stage} {h['runs']} runs, {h['hours']:.2f} h"
            + (f" (mean {60 * h['hours'] / h['runs']:.0f} min)" if h["runs"] else "")
            for stage, h in hours.items()
        )
        + f"; in all {sum(h['hours'] for h in hours.values()):.2f} h",
    ]
    return "\n".join(lines) + "\n"


def dose_plot(protocol: PretrainProtocol, by_demos: dict, path: Path) -> None:
    """Success (pooled over seeds, 95% intervals) against the offset from the nearest training
    view, the four arms, one panel per number of target demonstrations."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    offsets = list(protocol.view_groups())
    fig, axes = plt.subplots(1, len(by_demos), figsize=(5.2 * len(by_demos), 3.8), squeeze=False)
    for ax, (demos, cells) in zip(axes[0], by_demos.items(), strict=True):
        for i, (name, cell) in enumerate(cells.items()):
            x = np.array(offsets, dtype=float) + (i - 1.5) * 0.35
            rate = np.array([cell[f"offset{d}"]["pc_success"] for d in offsets])
            low = rate - np.array([cell[f"offset{d}"]["ci95"][0] for d in offsets])
            high = np.array([cell[f"offset{d}"]["ci95"][1] for d in offsets]) - rate
            ax.errorbar(x, rate, yerr=[low, high], marker="o", capsize=3, label=LABELS[name])
        ax.set_xticks(offsets)
        ax.set_xlabel("degrees from the nearest training view")
        ax.set_ylabel("closed-loop success (%)")
        ax.set_ylim(-3, 103)
        ax.set_title(f"fine-tuned on {demos} demonstrations (95% intervals)", fontsize=10)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def running_mean(curve: dict) -> tuple[np.ndarray, np.ndarray]:
    """(step, mean loss of the ``WINDOW`` steps up to it) along a logged loss curve: one logged
    step's loss is one batch's, too noisy to compare two curves by."""
    step, loss = np.asarray(curve["step"]), np.asarray(curve["loss"], dtype=float)
    every = step[1] - step[0] if len(step) > 1 else 1  # steps between two logged losses
    logs = int(min(len(loss), max(1, WINDOW // every)))
    return step[logs - 1 :], np.convolve(loss, np.ones(logs) / logs, mode="valid")


def loss_plot(losses: dict, path: Path) -> None:
    """Both pretraining losses per seed (running means over ``WINDOW`` steps), and per seed the
    3D model's minus the RGB model's: a seed's two models see the same batches, so the
    difference is what the 3D tokens change (the paper's argument predicts it below zero)."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, diff) = plt.subplots(1, 2, figsize=(10, 3.8))
    for color, (arm, curves) in zip(("C0", "C1"), losses.items(), strict=True):
        for i, curve in enumerate(curves.values()):
            label = f"{'RGB-D spatial tokens' if ARMS[arm] else 'RGB'}" if i == 0 else None
            ax.plot(*running_mean(curve), color=color, alpha=0.7, lw=1, label=label)
    rgb, spatial = losses.get("rgb", {}), losses.get("3d", {})
    for seed in sorted(set(rgb) & set(spatial), key=int):
        (step, a), (_, b) = running_mean(spatial[seed]), running_mean(rgb[seed])
        diff.plot(step, a - b, lw=1, label=f"seed {seed}")
    diff.axhline(0, color="k", lw=0.8)
    ax.set_ylabel(f"training loss, mean of {WINDOW} steps")
    diff.set_ylabel("3D minus RGB, same seed")
    for a in (ax, diff):
        a.set_xlabel("optimizer step")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8)
    ax.set_title("Pretraining on the cross-scene corpus (each line a seed)", fontsize=10)
    diff.set_title("What the 3D tokens change (below 0: lower loss)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def pilot_plot(losses: dict[str, dict], path: Path) -> None:
    """The pilot's pretraining losses (run name -> its loss curve), running means over
    ``WINDOW`` steps, to read the length and size off."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, curve in losses.items():
        ax.plot(*running_mean(curve), label=name)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"training loss, mean of {WINDOW} steps")
    ax.set_title("Pretraining pilot (seed 100, not a protocol seed)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
