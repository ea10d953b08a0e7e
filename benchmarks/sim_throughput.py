"""LIBERO simulation throughput: control steps per second with 0-3 rendered cameras and 1 or 2
worker processes, side by side in one run.

Each worker builds its own ``LiberoEnv`` (libero_spatial task 0; cameras agentview,
robot0_eye_in_hand and the MV-Bench view mv_090, in that order), resets, waits for the others,
then takes ``--steps`` steps with a small random action, rendering RGB-D for its cameras at every
step. Throughput = all workers' steps / the slowest worker's time. Then, on one worker, the fast
render mode (``LiberoEnv(antialias=False)``, no multisampling) against the default, the two
taking turns camera count by camera count.

    python benchmarks/sim_throughput.py                 # 128 x 128, 40 steps per worker
    python benchmarks/sim_throughput.py --size 224 --out benchmarks/results/sim_throughput.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from fourdvla.sim import LiberoEnv
from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG

CAMERAS = ("agentview", "robot0_eye_in_hand", "mv_090")


def worker(cameras: int, size: int, steps: int, barrier, results, antialias=True) -> None:
    names = CAMERAS[:cameras]
    extra = LIBERO_TABLETOP_RIG.cameras([90]) if "mv_090" in names else []
    env = LiberoEnv(
        "libero_spatial",
        0,
        cameras=names,
        extra_cameras=extra,
        height=size,
        width=size,
        hard_reset=False,
        antialias=antialias,
    )
    env.reset(0, render=bool(names))
    rng = np.random.default_rng(0)
    barrier.wait()
    start = time.perf_counter()
    for _ in range(steps):
        action = np.concatenate([rng.uniform(-0.3, 0.3, 6), [rng.integers(0, 2)]])
        env.step(action, render=bool(names))
    results.put(time.perf_counter() - start)
    env.close()


def measure(cameras: int, workers: int, size: int, steps: int, antialias: bool = True) -> dict:
    context = mp.get_context("spawn")  # each process makes its own EGL context
    barrier, results = context.Barrier(workers), context.Queue()
    procs = [
        context.Process(target=worker, args=(cameras, size, steps, barrier, results, antialias))
        for _ in range(workers)
    ]
    for p in procs:
        p.start()
    times = [results.get() for _ in procs]
    for p in procs:
        p.join()
    return {
        "cameras": cameras,
        "workers": workers,
        "antialias": antialias,
        "steps_per_s": workers * steps / max(times),
        "ms_per_step_per_worker": 1e3 * sum(times) / (workers * steps),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=128, help="image height = width, pixels")
    parser.add_argument("--steps", type=int, default=40, help="steps per worker")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()

    rows = []
    for workers in (1, 2):
        for cameras in (0, 1, 2, 3):
            rows.append(measure(cameras, workers, args.size, args.steps))
            r = rows[-1]
            print(
                f"  {cameras} cameras, {workers} workers: {r['steps_per_s']:.1f} steps/s",
                flush=True,
            )

    print(
        f"\nLIBERO libero_spatial, {args.size} x {args.size} RGB-D, {args.steps} steps per worker"
    )
    print(f"{'cameras':>7} | {'1 worker':>16} | {'2 workers':>16} | {'2 / 1':>6}")
    for cameras in (0, 1, 2, 3):
        one = next(r for r in rows if r["cameras"] == cameras and r["workers"] == 1)
        two = next(r for r in rows if r["cameras"] == cameras and r["workers"] == 2)
        print(
            f"{cameras:>7} | {one['steps_per_s']:>9.1f} steps/s | {two['steps_per_s']:>9.1f} "
            f"steps/s | {two['steps_per_s'] / one['steps_per_s']:>5.2f}x"
        )

    print("\nrender mode, 1 worker: default (4x multisampling) vs fast (antialias=False)")
    print(f"{'cameras':>7} | {'default':>16} | {'fast':>16} | {'fast / default':>14}")
    for cameras in (1, 2, 3):
        default = measure(cameras, 1, args.size, args.steps)  # again, right before the fast one
        fast = measure(cameras, 1, args.size, args.steps, antialias=False)
        rows += [{**default, "pair": "render"}, {**fast, "pair": "render"}]
        print(
            f"{cameras:>7} | {default['steps_per_s']:>9.1f} steps/s | "
            f"{fast['steps_per_s']:>9.1f} steps/s | "
            f"{fast['steps_per_s'] / default['steps_per_s']:>13.2f}x",
            flush=True,
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"args": vars(args), "results": rows}, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
