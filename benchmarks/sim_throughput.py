"""LIBERO simulation throughput: control steps per second with 0-3 rendered cameras and 1 or 2
worker processes, and the three render modes against each other, side by side in one run.

Each worker builds its own ``LiberoEnv`` (libero_spatial task 0; cameras agentview,
robot0_eye_in_hand and the MV-Bench view mv_090, in that order), resets, waits for the others,
then takes ``--steps`` steps with a small random action, rendering RGB-D for its cameras at every
step. Throughput = all workers' steps / the slowest worker's time.

1. Cameras x workers in the fast render mode (no multisampling, no reflections), with llvmpipe
   on one rasteriser thread per worker (what the worker pool sets) and on its default.
2. The render modes on one worker, taking turns round by round: ``libero`` (LIBERO's look),
   ``no-msaa`` (the committed experiments' mode) and ``fast``.

    python benchmarks/sim_throughput.py --out benchmarks/results/sim_throughput.json
"""

from __future__ import annotations

import multiprocessing as mp
import os
import statistics
import time

import harness
import numpy as np

CAMERAS = ("agentview", "robot0_eye_in_hand", "mv_090")


def worker(cameras, size, steps, mode, barrier, results) -> None:
    from fourdvla.sim import LiberoEnv
    from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG
    from fourdvla.sim.env import RENDER_MODES

    names = CAMERAS[:cameras]
    antialias, reflections = RENDER_MODES[mode]
    env = LiberoEnv(
        "libero_spatial",
        0,
        cameras=names,
        extra_cameras=LIBERO_TABLETOP_RIG.cameras([90]) if "mv_090" in names else [],
        height=size,
        width=size,
        hard_reset=False,
        antialias=antialias,
        reflections=reflections,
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


def measure(cameras: int, workers: int, size: int, steps: int, mode: str, lp_threads) -> dict:
    """Steps per second of ``workers`` processes (``lp_threads``: their LP_NUM_THREADS, None
    for llvmpipe's default, one per core)."""
    context = mp.get_context("spawn")  # each process makes its own GL context
    barrier, results = context.Barrier(workers), context.Queue()
    saved = os.environ.get("LP_NUM_THREADS")
    if lp_threads is None:
        os.environ.pop("LP_NUM_THREADS", None)
    else:
        os.environ["LP_NUM_THREADS"] = str(lp_threads)  # spawned children inherit it
    args = (cameras, size, steps, mode, barrier, results)
    procs = [context.Process(target=worker, args=args) for _ in range(workers)]
    for p in procs:
        p.start()
    times = [results.get() for _ in procs]
    for p in procs:
        p.join()
    if saved is None:
        os.environ.pop("LP_NUM_THREADS", None)
    else:
        os.environ["LP_NUM_THREADS"] = saved
    return {
        "cameras": cameras,
        "workers": workers,
        "mode": mode,
        "lp_threads": lp_threads,
        "steps_per_s": workers * steps / max(times),
        "ms_per_step_per_worker": 1e3 * sum(times) / (workers * steps),
    }


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument("--size", type=int, default=128, help="image height = width, pixels")
    p.add_argument("--steps", type=int, default=40, help="steps per worker")
    p.add_argument("--rounds", type=int, default=3, help="turns of each render mode")
    args = p.parse_args()

    rows = []
    print(f"fast mode, {args.size} x {args.size} RGB-D, {args.steps} steps per worker")
    print(f"{'cameras':>7} | {'workers':>7} | {'llvmpipe threads':>16} | {'steps/s':>8}")
    for workers in (1, 2):
        for cameras in (0, 1, 2, 3):
            for lp in (1, None) if cameras else (1,):
                rows.append(measure(cameras, workers, args.size, args.steps, "fast", lp))
                r = rows[-1]
                threads = "default" if lp is None else lp
                print(
                    f"{cameras:>7} | {workers:>7} | {threads:>16} | {r['steps_per_s']:8.1f}",
                    flush=True,
                )

    print("\nrender modes, 1 worker, 1 camera (agentview), one llvmpipe thread, taking turns")
    modes = ("libero", "no-msaa", "fast")
    turns = {m: [] for m in modes}
    for _ in range(args.rounds):
        for mode in modes:
            r = measure(1, 1, args.size, args.steps, mode, 1)
            turns[mode].append(r["steps_per_s"])
            rows.append({**r, "pair": "render modes"})
    medians = {m: statistics.median(v) for m, v in turns.items()}
    for mode in modes:
        print(
            f"{mode:>8}: {medians[mode]:5.1f} steps/s (rounds "
            f"{', '.join(f'{v:.1f}' for v in turns[mode])});"
            f" {medians[mode] / medians['no-msaa']:.2f}x no-msaa, "
            f"{medians[mode] / medians['libero']:.2f}x libero"
        )
    physics = next(r for r in rows if r["cameras"] == 0 and r["workers"] == 1)["steps_per_s"]
    print(f"physics alone, 1 worker: {physics:.1f} steps/s")
    harness.write(args.out, args, rows, render_mode_medians=medians)


if __name__ == "__main__":
    main()
