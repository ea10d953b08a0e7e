"""``fourdvla demo | experiment``: whole runs from recording to closed-loop success."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from fourdvla.cli.args import EvalWorkers, backend
from fourdvla.demo import DemoSettings, run_demo
from fourdvla.experiments import registry
from fourdvla.experiments.common import LABELS
from fourdvla.experiments.probes import PROBES
from fourdvla.jobs import session


@dataclass(frozen=True)
class DemoOptions:
    quick: bool = False
    """A smoke run of a few minutes, into its own folder."""
    out: str = ""
    """Where the demo writes (default outputs/demo, or outputs/demo-quick with --quick)."""
    workers: int = 2
    """Simulator processes."""


@dataclass(frozen=True)
class ExperimentOptions:
    name: tyro.conf.Positional[str]
    """An experiment (`fourdvla experiment list` names them), `list`, or `queue` (every
    experiment the driver runs, seed by seed, finished runs skipped)."""
    out: str = ""
    """Recordings, runs and evaluations (default: the experiment's folder under
    outputs/experiments)."""
    results: str = ""
    """One JSON per finished run, then the summary, table and plots (default results/<name>)."""
    workers: int = 2
    """Simulator processes."""
    quick: bool = False
    """The smoke run of a few minutes, into folders of its own."""
    ablate: bool = False
    """Also test each model without its input under study (3d: the spatial embedding;
    history: the history frames): is that input used at all?"""
    seeds: str = ""
    """Comma-separated: run only these of the protocol's seeds now (default: all)."""
    report: bool = False
    """Summarise the finished runs only; run nothing."""
    pool: Annotated[EvalWorkers, tyro.conf.arg(name="")] = field(default_factory=EvalWorkers)


def demo_command(args: DemoOptions) -> int:
    """Scripted demonstrations -> train the tiny 4D-VLA with and without its spatial tokens ->
    closed-loop success of both from the six MV-Bench training views, on this CPU."""
    changes = {"workers": args.workers, **({"out": args.out} if args.out else {})}
    settings = DemoSettings.smoke(**changes) if args.quick else DemoSettings(**changes)
    results = run_demo(settings)
    arms = results["arms"]
    episodes = arms["rgb"]["episodes"]
    print(
        f"demo: MV-Bench in-view (fast render mode), training seed {results['training_seed']}, "
        f"{episodes} "
        f"held-out episodes per model (closed loop, from the {len(results['view_azimuths_deg'])} "
        "training views):"
    )
    for arm, cells in arms.items():
        low, high = cells["ci95"]
        print(
            f"  {LABELS[arm]:<28} {cells['successes']}/{cells['episodes']} = "
            f"{cells['pc_success']:.0f}% (95% interval {low:.0f}-{high:.0f}%)"
        )
    overlap = results["intervals_overlap"]
    print(
        "one training seed is one draw (its randomness and this CPU's arithmetic): the intervals "
        + ("overlap, so this draw alone does not separate the arms" if overlap else "are apart")
        + "; the experiments' seed-level tests are in docs/results.md"
    )
    print(
        f"report: {settings.out}/report (record {results['record_s']:.0f} s, this run "
        f"{results['total_s']:.0f} s)"
    )
    return 0


def experiment_command(args: ExperimentOptions) -> int:
    """The paper's experiments, resumable run by run (``fourdvla.experiments.registry``);
    ``list`` names them, ``queue`` runs the driver's."""
    if args.name == "list":
        for experiment in registry.experiments().values():
            queue = "" if experiment.queue is None else f" (driver, order {experiment.queue})"
            print(f"{experiment.name:<16} {experiment.results():<28} {experiment.summary}{queue}")
        return 0
    if args.name == "queue":
        return queue_command(args)
    experiment = registry.get(args.name)
    protocol = experiment.quick() if args.quick else experiment.protocol()
    results = args.results or experiment.results(args.quick)
    if args.report:
        summary = experiment.report(protocol, results)
    else:
        out = args.out or experiment.out(args.quick)
        seeds = tuple(int(s) for s in args.seeds.split(",")) if args.seeds else None
        where = backend(args)
        with session(where):  # one Ray connection for every recording and evaluation
            summary = experiment.run(
                protocol,
                out,
                results,
                workers=args.workers,
                ablate=args.ablate,
                seeds=seeds,
                backend=where,
            )
    table = Path(results) / "table.md"
    if table.exists():
        print(table.read_text(), end="")
    print(f"results: {results} ({'complete' if summary['complete'] else 'incomplete'})")
    return 0


def queue_command(args: ExperimentOptions) -> int:
    """Every experiment the driver runs, in its order, one seed at a time (a run cut off
    leaves whole seeds); finished runs are skipped."""
    where = backend(args)
    with session(where):
        for experiment in registry.queued():
            protocol = experiment.protocol()
            for seed in protocol.seeds:
                summary = experiment.run(
                    protocol,
                    experiment.out(),
                    experiment.results(),
                    workers=args.workers,
                    ablate=experiment.ablate,
                    seeds=(seed,),
                    backend=where,
                )
            print(f"{experiment.name}: {'complete' if summary['complete'] else 'incomplete'}")
    return 0


def probe_command(argv: list[str]) -> int:
    """A probe of trained runs (``fourdvla.experiments.probes``), its options its own."""
    if not argv or argv[0] not in PROBES:
        named = argv[0] if argv else ""
        raise ValueError(f"probe: unknown {named!r}; choose from {', '.join(PROBES)}")
    importlib.import_module(f"fourdvla.experiments.probes.{argv[0]}").main(argv[1:])
    return 0
