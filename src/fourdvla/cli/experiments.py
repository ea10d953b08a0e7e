"""``fourdvla demo | experiment``: whole runs from recording to closed-loop success."""

from __future__ import annotations

import argparse
from pathlib import Path

from fourdvla.demo import DemoSettings, run_demo
from fourdvla.experiments import (
    ChaosProtocol,
    HistoryProtocol,
    MVBenchProtocol,
    PretrainProtocol,
    chaos,
    history,
    mvbench,
    pretrain_report,
    run_chaos,
    run_history,
    run_mvbench,
    run_pretrain,
)
from fourdvla.experiments.common import LABELS
from fourdvla.experiments.pretrain import run_pilot


def demo_command(args: argparse.Namespace) -> int:
    """Scripted demonstrations -> train the tiny 4D-VLA with and without its spatial tokens ->
    closed-loop success of both from the six MV-Bench training views, on this CPU."""
    changes = {"workers": args.workers, **({"out": args.out} if args.out else {})}
    settings = DemoSettings.smoke(**changes) if args.quick else DemoSettings(**changes)
    results = run_demo(settings)
    arms = results["arms"]
    episodes = arms["rgb"]["episodes"]
    print(
        f"demo: MV-Bench in-view, training seed {results['training_seed']}, {episodes} "
        f"held-out episodes per model (closed loop, from the {len(results['view_azimuths_deg'])} "
        "training views):"
    )
    for arm, cells in arms.items():
        low, high = cells["ci95"]
        print(
            f"  {LABELS[arm]:<28} {cells['successes']}/{cells['episodes']} = "
            f"{cells['pc_success']:.0f}% (95% interval {low:.0f}-{high:.0f}%)"
        )
    print(
        f"report: {settings.out}/report (record {results['record_s']:.0f} s, this run "
        f"{results['total_s']:.0f} s)"
    )
    return 0


def experiment_command(args: argparse.Namespace) -> int:
    """The paper's experiments, resumable run by run (``fourdvla.experiments``)."""
    protocol_type, run, report = {
        "chaos": (ChaosProtocol, run_chaos, chaos.report),
        "chaos-long": (ChaosProtocol, run_chaos, chaos.report),
        "mvbench": (MVBenchProtocol, run_mvbench, mvbench.report),
        "history": (HistoryProtocol, run_history, history.report),
        "history-budget": (HistoryProtocol, run_history, history.report),
        "pretrain": (PretrainProtocol, run_pretrain, pretrain_report.report),
    }.get(args.name, (PretrainProtocol, None, None))
    if args.name == "pretrain-pilot":
        return pilot_command(args)
    if args.quick:
        protocol = protocol_type.quick()
    elif args.name == "history-budget":
        protocol = HistoryProtocol.budget()
    elif args.name == "chaos-long":
        protocol = ChaosProtocol.long()
    else:
        protocol = protocol_type()
    quick = "-quick" if args.quick else ""
    results = args.results or f"results/{args.name}{quick}"
    # chaos and mvbench share their data, as the two history experiments do theirs
    store = {"history": "history", "pretrain": "pretrain"}.get(args.name.split("-")[0], "spatial")
    out = args.out or f"outputs/experiments/{store}{quick}"
    if args.report:
        summary = report(protocol, results)
    else:
        seeds = tuple(int(s) for s in args.seeds.split(",")) if args.seeds else None
        summary = run(protocol, out, results, workers=args.workers, ablate=args.ablate, seeds=seeds)
    print((Path(results) / "table.md").read_text(), end="")
    print(f"results: {results} ({'complete' if summary['complete'] else 'incomplete'})")
    return 0


def pilot_command(args: argparse.Namespace) -> int:
    """The pretraining pilot: loss curves that set the protocol's length and model size."""
    protocol = PretrainProtocol.quick() if args.quick else PretrainProtocol()
    quick = "-quick" if args.quick else ""
    results = args.results or f"results/pretrain-pilot{quick}"
    out = args.out or f"outputs/experiments/pretrain{quick}"
    steps = 4 if args.quick else 5000
    finals = run_pilot(protocol, out, results, workers=args.workers, steps=steps)
    for name, loss in finals.items():
        print(f"{name}: final loss {loss:.3f}")
    print(f"results: {results} (pilot_loss.png)")
    return 0
