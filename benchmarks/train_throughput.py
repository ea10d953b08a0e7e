"""Training throughput and peak memory per process, one against two processes, with and without
gradient checkpointing, for ``demo-cpu`` and the InternVL2.5-1B architecture.

- ``demo-cpu``: the recipe as it is (tiny model, agentview + wrist at 112 x 112, k = 3, batch 32);
- ``internvl2.5-1b``: ``libero-finetune``'s model and optimisation (current 448 x 448, 4 history
  frames at 224 x 224 from a window of 20, frozen vision tower, bf16 autocast) on the
  InternVL2.5-1B architecture, random init, at a small batch (``--batch-1b``).

Each configuration runs in fresh processes (one: ``python``; two: ``torchrun``, gloo on CPU,
NCCL on GPUs) through the trainer's own path: ``trainer._prepare`` builds the recipe's model,
AdamW groups and loader and hands them to accelerate, and ``_Run.micro_step`` is the training
step (forward, backward, clipping, AdamW, schedule), on batches of a synthetic episode store,
loaded before the clock starts. samples/s: the global batch over the median time of the timed
steps, after warm-up steps, each step timed on rank 0 between barriers. Peak memory: each
training process's peak resident set on CPU (``ru_maxrss``), ``torch.cuda.max_memory_allocated``
on a GPU, in MiB (``peak_mb``: 2^20 bytes). A two-process configuration whose expected memory
(twice the one-process peak) would not fit in the machine's available memory is skipped, and the
reason recorded.

On CPU the trainer gives each process its share of the cores (``engine.set_cpu_threads``), so
one process runs on every core and two on half each; ``--one-thread`` configurations also run as
one process on one thread, which tells the cost of threads from that of processes. Each row
records the machine's 1-minute load average before and after it: on a shared machine the
figures are only as steady as it is.

    python benchmarks/train_throughput.py --out benchmarks/results/train_throughput_cpu.json
    python benchmarks/train_throughput.py --configs demo-cpu --steps 10
    python benchmarks/train_throughput.py --device cuda --out train_throughput_gpu.json
    python benchmarks/train_throughput.py --device cuda --configs internvl2.5-1b --processes 1 \
        --batch-1b 16 --steps-1b 8 --warmup 2      # as scripts/gpu_check.sh runs it
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import harness

CONFIGS = ("demo-cpu", "internvl2.5-1b")


def recipe_for(config: str, batch: int, checkpointing: bool, preset: str = "internvl2.5-1b"):
    """The recipe of ``config`` at global batch ``batch``, without loader workers (the batches
    are loaded before the timing, and the trainer takes workers' cores from the processes');
    ``preset``: the architecture under libero-finetune's model (``--preset-1b``)."""
    from fourdvla.train import get_recipe

    changes = {"batch_size": batch, "num_workers": 0, "gradient_checkpointing": checkpointing}
    if config == "demo-cpu":
        return dataclasses.replace(get_recipe("demo-cpu"), **changes)
    return dataclasses.replace(get_recipe("libero-finetune"), preset=preset, **changes)


def build_store(root: Path, views: tuple[str, ...], size: int, samples: int) -> None:
    """Synthetic calibrated RGB-D episodes of 30 steps (rendered once and reused: the content does
    not change the cost), enough for ``samples`` samples; the first view is the synthetic scene's
    fixed camera, a second one its wrist camera."""
    import numpy as np

    from fourdvla.data.episode import Episode
    from fourdvla.data.store import EpisodeStore
    from fourdvla.synthetic import synthetic_episode

    steps = 30
    rendered = ("agentview", "wrist")[: len(views)]
    observations = synthetic_episode(steps=steps, size=(size, size), views=rendered)
    cameras = {
        name: {
            key: np.stack([o["cameras"][camera][key] for o in observations])
            for key in ("rgb", "depth", "K", "cam_to_base")
        }
        for name, camera in zip(views, rendered, strict=True)
    }
    store = EpisodeStore(root, create=True)
    rng = np.random.default_rng(0)
    for e in range(-(-samples // steps)):
        actions = rng.normal(0, 0.3, (steps, 7)).astype(np.float32)
        actions[:, 6] = rng.integers(0, 2, steps)
        instruction = observations[0]["instruction"]
        store.write(f"ep{e:03d}", Episode(instruction, actions, cameras, np.arange(steps) / 20.0))


def peak_memory_mb(device: str) -> float:
    import torch

    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def worker(args: argparse.Namespace) -> None:
    """One training process: warm-up and timed steps; writes its figures to args.result_dir."""
    import torch
    from accelerate.utils import set_seed

    from fourdvla.train import engine, trainer

    recipe = recipe_for(args.config, args.batch, args.checkpointing, args.preset_1b)
    out = Path(args.result_dir) / "run"
    accelerator = engine.make_accelerator(recipe, out, wandb=False)
    set_seed(recipe.seed)
    engine.set_cpu_threads(recipe, accelerator)
    if args.threads:
        torch.set_num_threads(args.threads)
    run = trainer._prepare(recipe, args.data, out, accelerator)
    run.model.train()
    # Loaded before the clock starts: the step is timed, not the loading (in the training
    # process here; benchmarks/loader_throughput.py measures it).
    loader = iter(run.loader)
    batches = [next(loader) for _ in range((args.warmup + args.steps) * recipe.grad_accumulation)]
    times = []
    for _ in range(args.warmup + args.steps):
        accelerator.wait_for_everyone()
        tick = time.perf_counter()
        for _ in range(recipe.grad_accumulation):
            run.micro_step(batches.pop(0))
        if args.device == "cuda":
            torch.cuda.synchronize()
        accelerator.wait_for_everyone()
        times.append(time.perf_counter() - tick)
    result = {
        "rank": accelerator.process_index,
        "step_s": times[args.warmup :],
        "peak_mb": peak_memory_mb(args.device),
        "threads": torch.get_num_threads(),
    }
    name = f"rank{accelerator.process_index}.json"
    (Path(args.result_dir) / name).write_text(json.dumps(result))
    accelerator.end_training()


def available_mb() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def measure(
    args, config: str, processes: int, checkpointing: bool, data: Path, threads: int = 0
) -> dict:
    batch = args.batch_demo if config == "demo-cpu" else args.batch_1b
    steps = args.steps if config == "demo-cpu" else args.steps_1b
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as result_dir:
        command = [
            __file__,
            "--worker",
            "--config",
            config,
            "--batch",
            str(batch),
            "--data",
            str(data),
            "--result-dir",
            result_dir,
            "--device",
            args.device,
            "--warmup",
            str(args.warmup),
            "--steps",
            str(steps),
            "--preset-1b",
            args.preset_1b,
        ]
        if checkpointing:
            command.append("--checkpointing")
        if threads:
            command += ["--threads", str(threads)]
        if processes == 1:
            command = [sys.executable, *command]
        else:
            port = str(29700 + os.getpid() % 200)
            command = [
                *(sys.executable, "-m", "torch.distributed.run", "--nproc_per_node"),
                *(str(processes), "--master_port", port, *command),
            ]
        start = time.perf_counter()
        subprocess.run(command, check=True)
        wall = time.perf_counter() - start
        ranks = [
            json.loads((Path(result_dir) / f"rank{r}.json").read_text()) for r in range(processes)
        ]
    step_s = statistics.median(ranks[0]["step_s"])
    return {
        "config": config,
        "preset": recipe_for(config, batch, checkpointing, args.preset_1b).preset,
        "processes": processes,
        "gradient_checkpointing": checkpointing,
        "batch": batch,
        "samples_per_s": batch / step_s,
        "median_step_s": step_s,
        "step_s": ranks[0]["step_s"],
        "peak_mb_per_process": [r["peak_mb"] for r in ranks],
        "threads_per_process": ranks[0]["threads"],
        "wall_s": wall,
        # The machine is shared: its 1-minute load average before and after the run.
        "load_average": [load, os.getloadavg()[0]],
    }


def table(rows: list[dict], device: str) -> str:
    memory = "peak RSS / process (MiB)" if device == "cpu" else "peak allocated / process (MiB)"
    lines = [
        "| config | processes | threads / process | gradient checkpointing | batch | samples/s "
        f"| s / step (median) | {memory} |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        checkpointing = "yes" if r["gradient_checkpointing"] else "no"
        head = (
            f"| {r['config']} | {r['processes']} | {r.get('threads_per_process', '')} | "
            f"{checkpointing} | {r['batch']}"
        )
        if "skipped" in r:
            lines.append(f"{head} | skipped: {r['skipped']} | | |")
            continue
        peaks = " / ".join(f"{m:.0f}" for m in r["peak_mb_per_process"])
        lines.append(f"{head} | {r['samples_per_s']:.3g} | {r['median_step_s']:.3g} | {peaks} |")
    return "\n".join(lines)


def run_config(args, config: str, data: Path) -> list[dict]:
    """Every case of ``config``: the processes asked for, each without and with gradient
    checkpointing; on CPU, with ``--one-thread``, one process on one thread as well (the trainer
    gives a lone process every core)."""
    cases = [(n, checkpointing, 0) for n in args.processes for checkpointing in (False, True)]
    if args.device == "cpu" and config in args.one_thread and 1 in args.processes:
        cases[2:2] = [(1, False, 1), (1, True, 1)]
    rows, one_process_peak = [], {}
    for n, checkpointing, threads in cases:
        need = n * one_process_peak.get(checkpointing, 0.0)
        if args.device == "cpu" and need > 0.9 * available_mb():
            rows.append(
                {
                    "config": config,
                    "processes": n,
                    "gradient_checkpointing": checkpointing,
                    "batch": args.batch_demo if config == "demo-cpu" else args.batch_1b,
                    "skipped": f"needs ~{need / 1024:.0f} GiB (the one-process peak x {n}), "
                    f"{available_mb() / 1024:.0f} GiB available",
                }
            )
            continue
        row = measure(args, config, n, checkpointing, data, threads)
        if n == 1 and not threads:
            one_process_peak[checkpointing] = row["peak_mb_per_process"][0]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--configs", default=",".join(CONFIGS))
    parser.add_argument("--processes", default="1,2")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--batch-demo", type=int, default=32, help="demo-cpu's global batch")
    parser.add_argument("--batch-1b", type=int, default=2, help="the 1B's global batch")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5, help="timed steps, demo-cpu")
    parser.add_argument("--steps-1b", type=int, default=2, help="timed steps, the 1B")
    parser.add_argument(
        "--preset-1b",
        default="internvl2.5-1b",
        help="the architecture of the internvl2.5-1b configuration (tiny: a quick dry run)",
    )
    parser.add_argument(
        "--one-thread",
        default=",".join(CONFIGS),
        help="configs also run as one process on one thread",
    )
    # The launched side.
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--config", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    parser.add_argument("--result-dir", help=argparse.SUPPRESS)
    parser.add_argument("--checkpointing", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--threads", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no GPU visible to torch")
    if args.device == "cpu" and torch.cuda.is_available():
        raise SystemExit("--device cpu: this machine has a GPU, which the trainer would use")
    args.processes = [int(p) for p in args.processes.split(",")]
    args.one_thread = args.one_thread.split(",")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for config in args.configs.split(","):
            model = recipe_for(config, 1, False, args.preset_1b).model_config()
            steps = args.warmup + max(args.steps, args.steps_1b)
            data = Path(tmp) / config
            samples = steps * max(args.batch_demo, args.batch_1b)
            build_store(data, model.views, max(model.current_size), samples)
            rows += run_config(args, config, data)
    result = {
        "device": args.device,
        "torch": torch.__version__,
        "warmup_steps": args.warmup,
        "timed_steps": {"demo-cpu": args.steps, "internvl2.5-1b": args.steps_1b},
        "rows": rows,
    }
    print(table(rows, args.device))
    harness.write(args.out, args, rows, **{k: v for k, v in result.items() if k != "rows"})


if __name__ == "__main__":
    main()
