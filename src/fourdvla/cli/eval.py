"""``fourdvla eval libero | mvbench``: closed-loop evaluation of a checkpoint."""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from fourdvla.cli.args import backend, parse_indices, render_flags, rig_azimuths
from fourdvla.eval import EvalSettings, evaluate_libero, evaluate_mvbench
from fourdvla.eval.report import azimuth_table, overall_summary, task_table
from fourdvla.model.hub import resolve_checkpoint


def eval_command(args: argparse.Namespace) -> int:
    """Closed-loop evaluation of a checkpoint in LIBERO or MV-Bench."""
    info = _evaluate(args)
    print(task_table(info))
    print(f"{overall_summary(info)}; {args.out}/eval_info.json")
    if args.benchmark == "mvbench":
        print(azimuth_table(info))
    overall = info["overall"]
    if not overall["complete"]:
        print(
            f"incomplete: {overall['n_missing']} episodes did not run; the same command runs them",
            file=sys.stderr,
        )
        for error in overall["worker_errors"]:
            print(f"  {error}", file=sys.stderr)
        return 1
    if overall["n_crashed"] and not args.allow_crashes:
        reasons = Counter(e["error"] for e in overall["errors"])
        print(
            f"crashed: {overall['n_crashed']} episodes raised instead of acting (a defect, not a "
            "failure of the model; --allow-crashes accepts them):",
            file=sys.stderr,
        )
        for reason, n in reasons.most_common():
            print(f"  {n} x {reason}", file=sys.stderr)
        return 1
    return 0


def _evaluate(args: argparse.Namespace) -> dict:
    if bool(args.checkpoint) == bool(args.server):
        raise ValueError("checkpoint: give a checkpoint or --server ws://host:port, one of them")
    # A Hub repository id becomes its cached snapshot here, once: the workers load that folder
    # and the settings hash its weights.
    settings = EvalSettings(
        resolve_checkpoint(args.checkpoint, revision=args.revision) if args.checkpoint else "",
        args.out,
        height=args.size,
        width=args.size,
        hard_reset=not args.soft_reset,
        max_steps=args.max_steps,
        execute=args.execute,
        **render_flags(args.render),
        server=args.server or "",
    )
    common = {
        "init_states": parse_indices(args.init_states),
        "seeds": parse_indices(args.seeds),
        "workers": args.workers,
        "tasks": parse_indices(args.tasks) if args.tasks else None,
        "backend": backend(args),
    }
    if args.benchmark == "libero":
        if args.views:
            raise ValueError("views: MV-Bench azimuths; `eval libero` uses the model's own views")
        return evaluate_libero(settings, suite=args.suite, **common)
    if args.suite != "libero_spatial":
        raise ValueError("suite: MV-Bench is libero_spatial seen from the rig")
    azimuths = rig_azimuths(args.views) if args.views else None
    return evaluate_mvbench(settings, azimuths=azimuths, **common)
