"""Where the model runs: p50 of ``FourDVLAPolicy.step`` on the main thread and on a worker
thread (the model loaded on that thread), each in a fresh process, alternated three times in one
run; the reason ``fourdvla serve`` runs the model on the main thread. Run it with
``OMP_NUM_THREADS=1`` to compare one OpenMP thread.

    python benchmarks/model_thread.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import harness


def step_p50(checkpoint: str, stream: list[dict], steps: int = 30) -> float:
    from fourdvla.model import FourDVLA
    from fourdvla.policy import FourDVLAPolicy

    policy = FourDVLAPolicy(FourDVLA.from_pretrained(checkpoint))
    for observation in stream:  # fill the window
        policy.step(observation)
    times = []
    for i in range(steps):
        tick = time.perf_counter()
        policy.step(stream[i % len(stream)])
        times.append(1e3 * (time.perf_counter() - tick))
    return statistics.median(times)


def measure(checkpoint: str, on_worker: bool, results) -> None:
    """In a fresh process: the step p50 with the model on the main or on a worker thread."""
    from fourdvla.synthetic import synthetic_episode

    episode = synthetic_episode(steps=8, size=(240, 320), views=("agentview",))
    stream = [{"instruction": o["instruction"], "cameras": o["cameras"]} for o in episode]
    if on_worker:
        with ThreadPoolExecutor(1) as worker:
            results.put(worker.submit(step_p50, checkpoint, stream).result())
    else:
        results.put(step_p50(checkpoint, stream))


def main() -> None:
    import multiprocessing as mp

    harness.parser(__doc__).parse_args()  # --help; the figures print

    import torch

    from fourdvla.model import FourDVLA

    context = mp.get_context("spawn")
    results = context.Queue()
    times: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = str(Path(tmp) / "tiny")
        FourDVLA.from_preset("tiny", views=("agentview",)).save_pretrained(checkpoint)
        for _ in range(3):
            for on_worker in (False, True):
                process = context.Process(target=measure, args=(checkpoint, on_worker, results))
                process.start()
                times[on_worker].append(results.get())
                process.join()
    main_ms, worker_ms = times[False], times[True]
    main_p50, worker_p50 = statistics.median(main_ms), statistics.median(worker_ms)
    print(f"torch threads: {torch.get_num_threads()}")
    print(f"main thread:   {main_p50:.1f} ms per step")
    print(f"worker thread: {worker_p50:.1f} ms per step ({worker_p50 / main_p50:.2f}x)")


if __name__ == "__main__":
    main()
