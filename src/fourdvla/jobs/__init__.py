"""Run many jobs over worker processes: one runner for recording, re-rendering, conversion and
evaluation.

``run(work, jobs, workers)`` calls ``work(job, resources)`` for every job in spawned worker
processes (a fork would copy GL contexts and the threads of torch and OpenCV), each worker taking
the next job when it finishes one, with a progress bar. ``work`` returns one result row, or
yields several (one per episode of a shard), each made by ``row``:

    {"status": "written" | "present" | "skipped" | "failed", "reason": str | None, **fields}

- ``written``: the job produced its output; ``present``: the output was there already (a
  resumed run); ``skipped``: the job ran and deliberately produced nothing, ``reason`` says why
  (an expert rollout that failed its task, a source the converter refuses);
- ``failed``: the job raised (``reason`` is the exception) or its worker process died (a crash
  in the simulator's C code); ``run`` makes these rows itself, with the fields ``describe(job)``
  gives.

A job that raises does not stop the others. ``Resources`` keeps what a worker builds once and
reuses while consecutive jobs ask for the same key (a simulator takes seconds to build, a model
longer); after a job raises, they are closed and built again, since they may be broken.

``Backend`` says where the workers are: spawned processes on this machine (the default), or Ray
actors on a cluster (``fourdvla.jobs.ray_pool``, the ray extra), with the same rows; there a
job whose worker died runs again (``Backend.retries``) and its rows carry ``retries``, the
reasons its earlier workers died.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

STATUSES = ("written", "present", "skipped", "failed")
BACKENDS = ("local", "ray")
T = TypeVar("T")


@dataclass(frozen=True)
class Backend:
    """Where ``run`` runs its workers.

    Attributes:
        kind: "local" (processes spawned on this machine) or "ray" (Ray actors; the ray extra).
        address: the Ray cluster: "" starts a local Ray for the run (or uses the one this
            process is connected to, or $RAY_ADDRESS); "auto" joins the cluster this node
            belongs to (``ray start``); or a head's ``host:6379`` or ``ray://host:10001``.
        cpus: CPUs each Ray worker asks for (a simulator renders on one).
        retries: how many times a job runs again after its Ray worker died (Ray restarts the
            worker: a crash in the simulator's C code, a killed process, a lost node).
        model_gpus: evaluations on Ray: when set, one actor asking for this many GPUs serves
            the model (``fourdvla serve``'s batched server) and the simulator workers act
            through it (``fourdvla.eval.cluster``); None: each worker loads the model itself.
    """

    kind: str = "local"
    address: str = ""
    cpus: float = 1.0
    retries: int = 2
    model_gpus: float | None = None

    def __post_init__(self):
        if self.kind not in BACKENDS:
            raise ValueError(f"backend: {self.kind!r} is not one of {BACKENDS}")
        if self.kind == "local" and (self.address or self.model_gpus is not None):
            raise ValueError("address and model_gpus: only with the ray backend")
        if self.cpus <= 0 or self.retries < 0 or (self.model_gpus or 0) < 0:
            raise ValueError("cpus must be > 0, retries >= 0 and model_gpus >= 0")


LOCAL = Backend()


def session(backend: Backend = LOCAL):
    """A context in which every ``run`` on ``backend`` shares one Ray connection: started (or
    joined) on entry and left on exit, unless this process was connected already; nothing for
    the local pool. Without it, each ``run`` on Ray connects for itself."""
    if backend.kind == "local":
        return contextlib.nullcontext()
    from fourdvla.jobs.ray_pool import ray_session  # the ray extra

    return ray_session(backend)


def row(status: str, reason: str | None = None, **fields) -> dict:
    """A result row: ``status`` (one of ``STATUSES``), ``reason`` and the job's own fields."""
    if status not in STATUSES:
        raise ValueError(f"status: {status!r} is not one of {STATUSES}")
    return {"status": status, "reason": reason, **fields}


def error_reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class Resources:
    """What a worker keeps between jobs: one object per slot, built again when its key changes.

    ``get("env", key, make)`` returns the slot's object while ``key`` stays the same, else closes
    it (``close()``, when it has one) and makes a new one. A context manager: leaving it closes
    everything.
    """

    def __init__(self):
        self._held: dict[str, tuple[Hashable, Any]] = {}

    def get(self, slot: str, key: Hashable, make: Callable[[], T]) -> T:
        held = self._held.get(slot)
        if held is not None and held[0] == key:
            return held[1]
        self.discard(slot)
        resource = make()
        self._held[slot] = (key, resource)
        return resource

    def discard(self, slot: str | None = None) -> None:
        """Close and forget the object in ``slot`` (every slot by default)."""
        for name in [slot] if slot is not None else list(self._held):
            _, resource = self._held.pop(name, (None, None))
            close = getattr(resource, "close", None)
            if close is not None:
                with contextlib.suppress(Exception):  # a broken simulator may fail to close too
                    close()

    def __enter__(self) -> Resources:
        return self

    def __exit__(self, *exc) -> None:
        self.discard()


def _rows(result) -> Iterable[dict]:
    return [result] if isinstance(result, dict) else result


def _serve(work: Callable, conn: Connection) -> None:
    """A worker process: run each job the parent sends until it sends None, reporting every row,
    then ``done`` or the job's failure."""
    with Resources() as resources:
        for job in iter(conn.recv, None):
            try:
                for result in _rows(work(job, resources)):
                    conn.send(("row", result))
                conn.send(("done", None))
            except Exception as exc:  # noqa: BLE001 - the job's failure is reported; the rest goes on
                resources.discard()
                conn.send(("failed", error_reason(exc)))


@dataclass
class _Worker:
    process: Any
    conn: Connection
    job: int | None = None  # index of the job it holds


def run(
    work: Callable[[Any, Resources], dict | Iterable[dict]],
    jobs: Sequence,
    workers: int = 1,
    describe: Callable[[Any], dict] = lambda job: {},
    progress: bool = True,
    desc: str = "jobs",
    total: int | None = None,
    initial: int = 0,
    postfix: Callable[[list[dict]], dict] | None = None,
    on_row: Callable[[dict], None] | None = None,
    backend: Backend = LOCAL,
    shared: Sequence[str | Path] = (),
) -> list[dict]:
    """Run ``work(job, resources)`` for every job; return the rows in job order.

    Args:
        work: a module-level function (or a ``functools.partial`` of one) returning a row or
            yielding rows; with ``workers > 0`` (or on Ray) it and the jobs must pickle.
        workers: processes to spawn (at most one per job); 0 runs the jobs in this process, or
            on Ray starts one worker per ``backend.cpus`` CPUs of the cluster.
        describe: job -> the fields of the ``failed`` row made for it.
        progress, desc, total, initial: the progress bar (``total``: rows expected, default one
            per job; ``initial``: rows done before this run).
        postfix: rows so far -> what the bar shows beside the count.
        on_row: called with each row as it arrives, in this process (to store it at once).
        backend: where the workers run (``Backend``).
        shared: folders the workers write into; each Ray worker checks that it sees them
            (a node without the shared filesystem would write where nobody reads).
    """
    if workers < 0:
        raise ValueError(f"workers: must be >= 0, got {workers}")
    jobs = list(jobs)
    rows: list[list[dict]] = [[] for _ in jobs]
    arrived: list[dict] = []
    expected = len(jobs) if total is None else total
    with tqdm(total=initial + expected, initial=initial, desc=desc, disable=not progress) as bar:

        def emit(index: int, result: dict) -> None:
            rows[index].append(result)
            arrived.append(result)
            if on_row is not None:
                on_row(result)
            if postfix is not None:
                bar.set_postfix(postfix(arrived), refresh=False)  # drawn by the update
            bar.update()

        def fail(index: int, reason: str, **fields) -> None:
            emit(index, row("failed", reason, **describe(jobs[index]), **fields))

        if backend.kind == "ray":
            from fourdvla.jobs.ray_pool import run_on_ray  # the ray extra

            run_on_ray(work, jobs, workers, backend, shared, emit, fail)
        elif workers == 0:
            _run_here(work, jobs, emit, fail)
        else:
            _run_spawned(work, jobs, min(workers, len(jobs)), emit, fail)
    return [result for job_rows in rows for result in job_rows]


def _run_here(work, jobs, emit, fail) -> None:
    with Resources() as resources:
        for index, job in enumerate(jobs):
            try:
                for result in _rows(work(job, resources)):
                    emit(index, result)
            except Exception as exc:  # noqa: BLE001 - the job's failure is reported; the rest goes on
                resources.discard()
                fail(index, error_reason(exc))


def _run_spawned(work, jobs, workers: int, emit, fail) -> None:
    """Hand the jobs out one at a time to ``workers`` processes; a process that exits while it
    holds a job has died (its pipe and exit are watched together, so nothing it sent is lost)."""
    context = mp.get_context("spawn")
    queue = iter(range(len(jobs)))
    pool = []
    try:
        for _ in range(workers):
            parent, child = context.Pipe()
            process = context.Process(target=_serve, args=(work, child))
            process.start()
            child.close()
            pool.append(_Worker(process, parent))
        for worker in pool:
            _hand_out(worker, jobs, queue)
        live = list(pool)
        while live:
            ready = wait([w.conn for w in live] + [w.process.sentinel for w in live])
            for worker in [w for w in live if w.conn in ready or w.process.sentinel in ready]:
                _receive(worker, jobs, queue, emit, fail)
                if worker.process.sentinel in ready:
                    worker.process.join()
                    if worker.job is not None:
                        code = worker.process.exitcode
                        fail(worker.job, f"worker process died (exit code {code})")
                    live.remove(worker)
        for index in queue:  # every worker died before these were handed out
            fail(index, "not run: every worker process died")
    finally:
        for worker in pool:
            if worker.process.is_alive():  # interrupted: stop the rest
                worker.process.terminate()
            worker.process.join()
            worker.conn.close()


def _receive(worker: _Worker, jobs, queue, emit, fail) -> None:
    """Everything ``worker`` has sent so far; a finished worker gets its next job."""
    while worker.conn.poll():
        try:
            kind, value = worker.conn.recv()
        except EOFError:  # it exited
            return
        if kind == "row":
            emit(worker.job, value)
            continue
        if kind == "failed":
            fail(worker.job, value)
        _hand_out(worker, jobs, queue)


def _hand_out(worker: _Worker, jobs, queue) -> None:
    worker.job = next(queue, None) if worker.process.is_alive() else None
    with contextlib.suppress(OSError):  # it died since: its exit is noticed next, holding the job
        worker.conn.send(None if worker.job is None else jobs[worker.job])
