"""Does a model with absolute temporal codes (``model.temporal=absolute``) read them as a clock?
The history experiment's absolute arm is tested again, closed loop on the experiment's own
protocol, with its table of step codes shifted by ``s`` steps: at episode step t the model
reads the code it learned for step t - s, so with s > 0 it believes it is s steps earlier than
it is, with s < 0 later. Where the scripted expert's trajectories of a task keep much the same
timing from one episode to the next, a step code alone can tell the phase of the task
(approach, the grasp pause, lift); a model that leans on it fails when the clock is off, one
that reads the images does not. The script also reports the training trajectories' lengths
per task (``episode_steps``), the spread of that timing.

    fourdvla probe absolute_clock outputs/experiments/history/runs/absolute_seed0 \
        --shifts=-20,20 --out results/diagnostics/absolute_clock_seed0.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from fourdvla.data.store import EpisodeStore
from fourdvla.experiments.common import evaluate_run
from fourdvla.experiments.history import HistoryProtocol
from fourdvla.experiments.probes import run_store
from fourdvla.experiments.results import interval
from fourdvla.model import FourDVLA


def shifted(model: Path, shift: int) -> Path:
    """A copy of ``model`` whose step code at t is the one it learned for t - shift (the first
    and last entries repeat at the table's ends)."""
    path = model.parent / f"model_clock{shift:+d}"
    if not (path / "model.safetensors").exists():
        network = FourDVLA.from_pretrained(model)
        if network.config.temporal != "absolute":
            raise ValueError(f"{model}: temporal {network.config.temporal!r}, not 'absolute'")
        table = network.temporal_encoding.embedding.weight
        steps = torch.arange(table.shape[0])
        with torch.no_grad():
            table.copy_(table[(steps - shift).clamp(0, table.shape[0] - 1)].clone())
        network.save_pretrained(path)
    return path


def episode_steps(store: EpisodeStore) -> dict[str, list[int]]:
    """Shortest and longest trajectory of each task in ``store``, in control steps."""
    steps: dict[str, list[int]] = {}
    for name in store.names():
        with store.open(name) as episode:
            task = f"task{episode.metadata['task']}"
            steps.setdefault(task, []).append(len(episode))
    return {task: [min(n), max(n)] for task, n in sorted(steps.items())}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "run", type=Path, help="a trained absolute arm's run folder, <experiment out>/runs/<name>"
    )
    parser.add_argument("--shifts", default="-20,20", help="clock shifts in steps, comma-separated")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument("--store", type=Path, help="the run's episode store (default: its own)")
    args = parser.parse_args(argv)
    protocol = HistoryProtocol()
    out = args.run.parent.parent  # the experiment's folder: its stores, runs/, eval/
    lengths = episode_steps(run_store(args.run, args.store))
    print(
        "training trajectories, steps by task: "
        + ", ".join(f"{task} {low}-{high}" for task, (low, high) in lengths.items())
    )
    results = {}
    for shift in (int(s) for s in args.shifts.split(",")):
        checkpoint = shifted(args.run / "model", shift)
        counts, _ = evaluate_run(
            checkpoint,
            out / "eval" / f"{args.run.name}_clock{shift:+d}",
            None,
            protocol.recording,
            protocol.evaluation,
            args.workers,
            progress=True,
        )
        low, high = interval(counts["successes"], counts["episodes"])
        results[f"{shift:+d}"] = {**counts, "ci95": [low, high]}
        print(
            f"clock {shift:+d} steps: {counts['successes']}/{counts['episodes']} "
            f"({low:.0f}-{high:.0f}%)"
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(
            json.dumps(
                {"run": str(args.run), "episode_steps": lengths, "shifts": results}, indent=1
            )
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
