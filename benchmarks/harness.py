"""What every benchmark shares: the ``--out`` option, the machine's facts (with its load, since
a shared machine's milliseconds drift), paired timing of alternatives, and the JSON written.

Paired timing: the alternatives take turns, round by round, so the n-th measurement of each ran
within moments of the others; ratios of their medians are then far steadier than the absolute
times, which a shared machine's load moves by a fifth or more between runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from fourdvla.hardware import machine_facts


def parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser with the benchmark's first docstring line and ``--out``."""
    p = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    p.add_argument("--out", help="write the results as JSON here")
    return p


def machine() -> dict:
    """The machine's facts, its GPUs (names, torch's CUDA version) and its 1-, 5- and 15-minute
    load averages now."""
    import torch

    gpus = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    cuda = {"gpus": gpus, "cuda": torch.version.cuda} if gpus else {}
    return {**machine_facts(), **cuda, "load_average": list(os.getloadavg())}


def paired(alternatives: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Seconds of each alternative, called once per round in turn (``rounds`` rounds)."""
    times: dict[str, list[float]] = {name: [] for name in alternatives}
    for _ in range(rounds):
        for name, call in alternatives.items():
            tick = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - tick)
    return times


def median_ms(seconds: list[float]) -> float:
    return 1e3 * statistics.median(seconds)


def write(out: str | None, args: argparse.Namespace, results, **extra) -> None:
    """Write ``{"args", "machine", "results", **extra}`` to ``out`` (when given)."""
    if not out:
        return
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"args": vars(args), "machine": machine(), "results": results, **extra}
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {path}")
