"""``fourdvla eval libero | mvbench``: closed-loop evaluation of a checkpoint."""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field, fields
from typing import Annotated, Literal

import tyro

from fourdvla.cli.args import (
    EvalWorkers,
    RenderName,
    backend,
    parse_indices,
    render_flags,
    rig_azimuths,
)
from fourdvla.eval import EvalSettings, evaluate_libero, evaluate_mvbench
from fourdvla.eval.report import azimuth_table, overall_summary, task_table
from fourdvla.model.hub import resolve_checkpoint

_SETTINGS = {f.name: f.default for f in fields(EvalSettings)}  # the library's defaults, once


@dataclass(frozen=True)
class EvalOptions:
    out: str
    """Results folder (episodes.jsonl, eval_info.json); an evaluation there resumes."""
    checkpoint: tyro.conf.Positional[str] = ""
    """A from_pretrained folder or a Hub repository id (or --server)."""
    server: str = ""
    """ws://host:port of a fourdvla serve running the model, instead of a checkpoint: the
    simulator runs here."""
    revision: str = ""
    """The Hub repository's branch, tag or commit when the checkpoint is a repository id."""
    suite: str = "libero_spatial"
    """The LIBERO suite (MV-Bench is libero_spatial)."""
    tasks: str = ""
    """Task indices, e.g. 0-9 or 0,3 (empty: every task of the suite)."""
    init_states: str = "0-49"
    """Init state indices."""
    seeds: str = "0-2"
    """Simulator seeds."""
    views: str = ""
    """MV-Bench: the rig views, train, test, all or azimuths like 0,15 (empty: all)."""
    workers: int = 1
    """Simulator processes."""
    size: int = 256
    """Render height = width, pixels."""
    max_steps: int = _SETTINGS["max_steps"]
    """Step limit after the wait steps (0: the suite's)."""
    execute: int = _SETTINGS["execute"]
    """Actions of each predicted chunk executed before re-planning (1..chunk)."""
    soft_reset: bool = False
    """Reset in place (fast) instead of the protocol's hard reset."""
    render: RenderName = "libero"
    """Render mode: libero, no-msaa or fast (evaluate as the training data was rendered)."""
    device: str = _SETTINGS["device"]
    """Where the model runs: cpu, cuda or cuda:N; on a GPU one batched model answers every
    simulator worker."""
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = _SETTINGS["dtype"]
    """The model's dtype; auto: bfloat16 on a GPU that has it (else float16), the checkpoint's
    own on the CPU (float32 for half precision on a CPU without bf16 units)."""
    batched: bool | None = _SETTINGS["batched"]
    """One model in this process answers every worker's steps, batched (default: on a GPU
    only); False: each worker loads its own."""
    allow_crashes: bool = False
    """Exit 0 even when episodes crashed (raised instead of acting); by default a crash is a
    defect and the command exits 1."""
    pool: Annotated[EvalWorkers, tyro.conf.arg(name="")] = field(default_factory=EvalWorkers)


def libero_command(args: EvalOptions) -> int:
    """Closed-loop evaluation of a checkpoint in LIBERO."""
    return eval_command(args, "libero")


def mvbench_command(args: EvalOptions) -> int:
    """Closed-loop evaluation of a checkpoint on MV-Bench."""
    return eval_command(args, "mvbench")


def eval_command(args: EvalOptions, benchmark: str) -> int:
    """Evaluate, print the tables, and exit 1 if an episode did not run or crashed."""
    info = _evaluate(args, benchmark)
    print(task_table(info))
    print(f"{overall_summary(info)}; {args.out}/eval_info.json")
    if benchmark == "mvbench":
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


def _evaluate(args: EvalOptions, benchmark: str) -> dict:
    if bool(args.checkpoint) == bool(args.server):
        raise ValueError("checkpoint: give a checkpoint or --server ws://host:port, one of them")
    # A Hub repository id becomes its cached snapshot here, once: the workers load that folder
    # and the settings hash its weights.
    settings = EvalSettings(
        resolve_checkpoint(args.checkpoint, revision=args.revision or None)
        if args.checkpoint
        else "",
        args.out,
        height=args.size,
        width=args.size,
        hard_reset=not args.soft_reset,
        max_steps=args.max_steps,
        execute=args.execute,
        **render_flags(args.render),
        server=args.server,
        device=args.device,
        dtype=args.dtype,
        batched=args.batched,
    )
    common = {
        "init_states": parse_indices(args.init_states),
        "seeds": parse_indices(args.seeds),
        "workers": args.workers,
        "tasks": parse_indices(args.tasks) if args.tasks else None,
        "backend": backend(args),
    }
    if benchmark == "libero":
        if args.views:
            raise ValueError("views: MV-Bench azimuths; `eval libero` uses the model's own views")
        return evaluate_libero(settings, suite=args.suite, **common)
    if args.suite != "libero_spatial":
        raise ValueError("suite: MV-Bench is libero_spatial seen from the rig")
    azimuths = rig_azimuths(args.views) if args.views else None
    return evaluate_mvbench(settings, azimuths=azimuths, **common)
