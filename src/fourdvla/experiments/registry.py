"""The experiments by name: what the command line offers, where each writes, and what the
driver (``fourdvla experiment queue``, ``scripts/run_experiments.sh``) runs, all read from here.

An experiment module calls ``register`` at import with an ``Experiment``: its name, its
protocol (and the quick one), how to run and summarise it, and the recordings folder it shares.
``experiments()`` imports every module of this package once, so a new experiment is one module
(and its tests), nothing else (``docs/extending.md``).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

RESULTS_ROOT = "results"
OUTPUTS_ROOT = "outputs/experiments"


@dataclass(frozen=True)
class Experiment:
    """One experiment.

    Attributes:
        name: its command-line name (``fourdvla experiment <name>``), and its results folder's.
        summary: one line for ``--help`` and ``fourdvla experiment list``.
        protocol / quick: the registered protocol, and the smoke run's.
        run: ``run(protocol, out, results, workers, progress, ablate, seeds, backend) ->
            summary`` (a dict with ``complete``), resuming what ``results`` lacks; recording
            and evaluation run over ``workers`` of ``backend`` (``fourdvla.jobs.Backend``).
        report: ``report(protocol, results) -> summary``, rewriting the summary, table and
            plots from the finished runs alone.
        recordings: the folder under ``outputs/experiments`` its recordings, runs and
            evaluations go to; experiments that share data name the same one.
        queue: the driver's order (lowest first; None: the driver leaves it alone), and
            ``ablate``: whether it runs the test-time ablations.
    """

    name: str
    summary: str
    protocol: Callable[[], object]
    quick: Callable[[], object]
    run: Callable[..., dict]
    report: Callable[[object, str | Path], dict]
    recordings: str
    queue: int | None = None
    ablate: bool = False

    def results(self, quick: bool = False) -> str:
        return f"{RESULTS_ROOT}/{self.name}{'-quick' if quick else ''}"

    def out(self, quick: bool = False) -> str:
        return f"{OUTPUTS_ROOT}/{self.recordings}{'-quick' if quick else ''}"


_REGISTERED: dict[str, Experiment] = {}


def register(experiment: Experiment) -> Experiment:
    """Add an experiment (at its module's import); a second one of the same name is refused."""
    known = _REGISTERED.get(experiment.name)
    if known is not None and known != experiment:
        raise ValueError(f"experiment: {experiment.name!r} is registered twice")
    _REGISTERED[experiment.name] = experiment
    return experiment


def experiments() -> dict[str, Experiment]:
    """Every registered experiment, in registration order (the modules in name order)."""
    package = importlib.import_module("fourdvla.experiments")
    for module in sorted(m.name for m in pkgutil.iter_modules(package.__path__)):
        importlib.import_module(f"fourdvla.experiments.{module}")
    return dict(_REGISTERED)


def queued() -> list[Experiment]:
    """The experiments the driver runs, in its order."""
    found = [e for e in experiments().values() if e.queue is not None]
    return sorted(found, key=lambda e: e.queue)


def get(name: str) -> Experiment:
    found = experiments()
    if name not in found:
        raise ValueError(f"experiment: unknown {name!r}; choose from {', '.join(found)}")
    return found[name]
