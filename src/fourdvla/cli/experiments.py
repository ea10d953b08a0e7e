"""``fourdvla demo | experiment``: whole runs from recording to closed-loop success."""

from __future__ import annotations

import argparse
from pathlib import Path

from fourdvla.demo import DemoSettings, run_demo
from fourdvla.experiments import (
    ChaosProtocol,
    HistoryProtocol,
    MVBenchProtocol,
    chaos,
    history,
    mvbench,
    run_chaos,
    run_history,
    run_mvbench,
)


def demo_command(args: argparse.Namespace) -> int:
    """Scripted demonstrations -> train the tiny 4D-VLA -> closed-loop success, on this CPU."""
    changes = {"workers": args.workers, "spatial": not args.no_spatial}
    if args.out:  # else the default folder of a full or a quick run
        changes["out"] = args.out
    settings = DemoSettings.quick(**changes) if args.quick else DemoSettings(**changes)
    results = run_demo(settings)
    t = results["timings_s"]
    print(
        f"demo: {results['demonstrations']} demonstrations, held-out success "
        f"{results['successes']}/{results['episodes']} = {results['pc_success']:.0f}% "
        f"(record {t['record_s']:.0f} s, train {t['train_s']:.0f} s, eval {t['eval_s']:.0f} s)"
    )
    print(f"report: {settings.out}/report")
    return 0


def experiment_command(args: argparse.Namespace) -> int:
    """The paper's experiments, resumable run by run (``fourdvla.experiments``)."""
    protocol_type, run, report = {
        "chaos": (ChaosProtocol, run_chaos, chaos.report),
        "chaos-long": (ChaosProtocol, run_chaos, chaos.report),
        "mvbench": (MVBenchProtocol, run_mvbench, mvbench.report),
        "history": (HistoryProtocol, run_history, history.report),
        "history-budget": (HistoryProtocol, run_history, history.report),
    }[args.name]
    if args.quick:
        protocol = protocol_type.quick()
    elif args.name == "history-budget":
        protocol = HistoryProtocol.budget()
    elif args.name == "chaos-long":
        protocol = ChaosProtocol.long()
    else:
        protocol = protocol_type()
    quick = "-quick" if args.quick else ""
    results = args.results or f"benchmarks/results/{args.name}{quick}"
    # chaos and mvbench share their data, as the two history experiments do theirs
    store = "history" if args.name.startswith("history") else "spatial"
    out = args.out or f"outputs/experiments/{store}{quick}"
    if args.report:
        summary = report(protocol, results)
    else:
        seeds = tuple(int(s) for s in args.seeds.split(",")) if args.seeds else None
        summary = run(protocol, out, results, workers=args.workers, ablate=args.ablate, seeds=seeds)
    print((Path(results) / "table.md").read_text(), end="")
    print(f"results: {results} ({'complete' if summary['complete'] else 'incomplete'})")
    return 0
