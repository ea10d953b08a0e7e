"""Jobs per minute through ``fourdvla.jobs.run``, the local pool against Ray on this machine.

The same jobs on the same number of workers, paired round by round, and the overhead per job.

Two kinds of job: ``noop`` returns its row at once (what the runner itself costs a job) and
``spin`` does a fixed amount of CPU work, ``--job-ms`` long in this process before the rounds
(a job with something to do). Every run starts its workers (spawned processes, or Ray actors) and
hands out its jobs; runs of two sizes (``--jobs-small`` and ``--jobs``) separate the cost per job
(the slope) from the cost per run (the start-up: the intercept). Ray itself starts once, before
the rounds, and its start-up is reported apart: a cluster outlives many runs.

    python benchmarks/jobs_throughput.py --out benchmarks/results/jobs_throughput.json
"""

from __future__ import annotations

import statistics
import time
from functools import partial

from harness import machine, paired, parser, write

from fourdvla.jobs import Backend, row, run, session

RAY = Backend("ray")


def noop(job, resources):
    return row("written", job=job)


def spin(job, resources, loops: int):
    total = 0
    for i in range(loops):
        total += i
    return row("written", job=job)


def loops_for(ms: float) -> int:
    """Loops of ``spin`` taking ``ms`` here (the fastest of five tries of a calibrated count)."""
    probe = 1_000_000
    best = min(_seconds(partial(spin, loops=probe)) for _ in range(5))
    return max(1, int(probe * ms / 1e3 / best))


def _seconds(work) -> float:
    tick = time.perf_counter()
    work(0, None)
    return time.perf_counter() - tick


def measure(work, sizes: tuple[int, int], workers: int, rounds: int) -> dict:
    """Median seconds of a run of each size on each backend, paired, with the rows checked
    alike; then jobs per minute, the cost per job (slope) and per run (intercept)."""
    calls = {}
    for name, backend in (("local", Backend()), ("ray", RAY)):
        for n in sizes:
            calls[f"{name}/{n}"] = partial(
                run, work, range(n), workers, progress=False, backend=backend
            )
    rows = {key: call() for key, call in calls.items()}  # once each: the same rows
    assert all(rows[f"ray/{n}"] == rows[f"local/{n}"] for n in sizes)
    times = paired(calls, rounds)
    small, large = sizes
    result = {}
    for name in ("local", "ray"):
        med = {n: statistics.median(times[f"{name}/{n}"]) for n in sizes}
        slope = (med[large] - med[small]) / (large - small)
        result[name] = {
            "seconds": {str(n): [round(t, 3) for t in times[f"{name}/{n}"]] for n in sizes},
            "median_s": {str(n): round(med[n], 3) for n in sizes},
            "jobs_per_min": round(60 * large / med[large], 1),
            "ms_per_job": round(1e3 * slope, 2),
            "start_s": round(med[small] - slope * small, 2),
        }
    result["ray_extra_ms_per_job"] = round(
        result["ray"]["ms_per_job"] - result["local"]["ms_per_job"], 2
    )
    result["ray_extra_start_s"] = round(result["ray"]["start_s"] - result["local"]["start_s"], 2)
    return result


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--workers", type=int, default=2, help="workers of every run")
    p.add_argument("--jobs", type=int, default=200, help="jobs of the large runs")
    p.add_argument("--jobs-small", type=int, default=20, help="jobs of the small runs")
    p.add_argument("--job-ms", type=float, default=50.0, help="a spin job's CPU time")
    p.add_argument("--rounds", type=int, default=3, help="paired rounds of every run")
    args = p.parse_args()
    sizes = (args.jobs_small, args.jobs)
    loops = loops_for(args.job_ms)
    tick = time.perf_counter()
    with session(RAY):
        ray_start = time.perf_counter() - tick
        results = {
            "noop": measure(noop, sizes, args.workers, args.rounds),
            "spin": measure(partial(spin, loops=loops), sizes, args.workers, args.rounds),
        }
    results["ray_start_s"] = round(ray_start, 1)
    results["spin_loops"] = loops
    for kind in ("noop", "spin"):
        r = results[kind]
        for name in ("local", "ray"):
            print(
                f"{kind:>4} {name:>5}: {r[name]['jobs_per_min']:>8.1f} jobs/min "
                f"({args.jobs} jobs), {r[name]['ms_per_job']:.2f} ms a job, "
                f"{r[name]['start_s']:.2f} s a run's start"
            )
        print(
            f"{kind:>4}  Ray adds {r['ray_extra_ms_per_job']:.2f} ms a job and "
            f"{r['ray_extra_start_s']:.2f} s a run"
        )
    print(f"Ray's own start: {ray_start:.1f} s; machine load {machine()['load_average']}")
    write(args.out, args, results)


if __name__ == "__main__":
    main()
