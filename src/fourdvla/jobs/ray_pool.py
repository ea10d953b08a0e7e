"""Ray behind ``fourdvla.jobs.run`` (``Backend(kind="ray")``, the ray extra): the same jobs, rows
and resources as the local pool, on the nodes of a cluster.

Each worker is a Ray actor asking for ``Backend.cpus`` CPUs and holding one ``Resources`` (its
simulator, its model) between jobs, as a spawned worker does. The driver hands each actor one
job at a time, in job order, and gets the job's rows back when it ends (a job that raises: its
rows so far, then the ``failed`` row with the reason, as in the local pool).

A worker that dies (a crash in C code, a killed process, a lost node) is restarted by Ray, and
the job it held runs again, up to ``Backend.retries`` times, on whichever worker is free; its
rows then carry ``retries``, the reasons its earlier workers died. A job whose every try died
fails as in the local pool: "worker process died (...)". A job's rows come back together, so a
try that died leaves none: a shard run again finds the episodes written before it as
``present``, since every file lands by an atomic rename.

Workers write into the folders the jobs name, so on a cluster those are on a filesystem every
node mounts at the same path. ``run``'s ``shared`` folders are checked: the driver leaves a
token file in each, and a worker that does not see it fails to start, naming its node.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import uuid
from collections import deque
from pathlib import Path

import ray
from ray.exceptions import RayActorError
from tqdm import tqdm

from fourdvla.jobs import Backend, Resources, _rows, error_reason

# How long a worker looks for the token files: NFS caches a folder's listing for up to a minute.
SHARED_WAIT_S = 60.0
# How long the driver waits with no worker placed before it says so (once per such wait).
WAITING_NOTE_S = 60.0


@contextlib.contextmanager
def ray_session(backend: Backend):
    """Connected to Ray for the block (``fourdvla.jobs.session``)."""
    if ray.is_initialized():
        yield
        return
    ray.init(**init_options(backend))
    try:
        yield
    finally:
        ray.shutdown()


def init_options(backend: Backend) -> dict:
    """``ray.init``'s arguments: join ``backend.address`` (or $RAY_ADDRESS), else start a local
    Ray whose workers import what this process imports, as spawned workers do."""
    quiet = {"logging_level": logging.WARNING}
    address = backend.address or os.environ.get("RAY_ADDRESS", "")
    if address:
        return {"address": address, **quiet}
    path = os.pathsep.join(p for p in sys.path if p)
    return {
        "address": "local",
        "include_dashboard": False,
        "runtime_env": {"env_vars": {"PYTHONPATH": path}},
        **quiet,
    }


class Worker:
    """One worker of the pool (a Ray actor): runs jobs with its own ``Resources``."""

    def __init__(self, work, tokens: dict[str, str]):
        _check_shared(tokens)
        self.work, self.resources = work, Resources()

    @ray.method(max_task_retries=-1)  # asked again across a restart, never failed by one
    def ready(self) -> bool:
        return True

    def run(self, job) -> tuple[list[dict], str | None]:
        """The job's rows, and the reason it failed (None when it did not)."""
        rows: list[dict] = []
        try:
            rows.extend(_rows(self.work(job, self.resources)))
        except Exception as exc:  # noqa: BLE001 - the job's failure is reported; the rest goes on
            self.resources.discard()
            return rows, error_reason(exc)
        return rows, None


def _check_shared(tokens: dict[str, str]) -> None:
    """Wait for every folder's token file to show; RuntimeError naming the node if one does not."""
    deadline = time.monotonic() + SHARED_WAIT_S
    while missing := [f for f, name in tokens.items() if not (Path(f) / name).exists()]:
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"node {ray.util.get_node_ip_address()} does not see {missing}: the folders a "
                "run writes into must be on a filesystem every node mounts at the same path"
            )
        time.sleep(1.0)


@contextlib.contextmanager
def shared_tokens(folders):
    """A token file in each folder (created if needed), removed at the end: folder -> its name."""
    name = f".fourdvla-workers-{uuid.uuid4().hex[:12]}"
    made: dict[str, str] = {}
    try:
        for folder in dict.fromkeys(str(f) for f in folders):
            Path(folder).mkdir(parents=True, exist_ok=True)
            (Path(folder) / name).touch()
            made[folder] = name
        yield made
    finally:
        for folder in made:
            (Path(folder) / name).unlink(missing_ok=True)


def run_on_ray(work, jobs, workers: int, backend: Backend, shared, emit, fail) -> None:
    """``fourdvla.jobs.run`` on Ray: ``workers`` actors (0: one per ``backend.cpus`` CPUs of the
    cluster, at most one per job), killed at the end."""
    with ray_session(backend), shared_tokens(shared) as tokens:
        if not jobs:
            return
        count = workers or max(1, int(ray.cluster_resources().get("CPU", 1) // backend.cpus))
        actor = ray.remote(Worker).options(
            num_cpus=backend.cpus, max_restarts=-1, max_task_retries=0
        )
        work_ref = ray.put(work)
        pool = [actor.remote(work_ref, tokens) for _ in range(min(count, len(jobs)))]
        try:
            _Driver(jobs, backend.retries, emit, fail).drive(pool)
        finally:
            for worker in pool:
                ray.kill(worker)


def _note_waiting(workers: int) -> None:
    free = ray.available_resources().get("CPU", 0)
    tqdm.write(
        f"waiting for the cluster to place {workers} workers ({free:g} CPUs free now)",
        file=sys.stderr,
    )


def died(exc: RayActorError) -> str:
    return f"worker process died ({type(exc).__name__})"


class _Driver:
    """Hands out the jobs, one at a time to each live worker, in job order; a job whose worker
    died goes back to the front of the queue until it has died ``retries + 1`` times. A worker
    gets jobs once it answers: one the cluster has not placed yet (no CPU free), or one that
    died and is restarting, holds none, so no job waits on a worker that may never come."""

    def __init__(self, jobs, retries: int, emit, fail):
        self.jobs, self.retries, self.emit, self.fail = jobs, retries, emit, fail
        self.queue = deque(range(len(jobs)))
        self.deaths: dict[int, list[str]] = {}
        self.pending: dict = {}  # reference -> (worker, job index, or None for "ready")
        self.lost = ""  # why the last worker that could not start did not

    def drive(self, pool) -> None:
        for worker in pool:
            self.pending[worker.ready.remote()] = (worker, None)
        idle: list = []
        while self.queue or any(index is not None for _, index in self.pending.values()):
            while idle and self.queue:
                worker, index = idle.pop(), self.queue.popleft()
                self.pending[worker.run.remote(self.jobs[index])] = (worker, index)
            if not self.pending:  # no worker left that could start
                break
            ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=WAITING_NOTE_S)
            if not ready:
                if not idle and all(index is None for _, index in self.pending.values()):
                    _note_waiting(len(pool))
                continue
            worker, index = self.pending.pop(ready[0])
            if self._answered(ready[0], worker, index):
                idle.append(worker)
        why = f": {self.lost}" if self.lost else ""
        for index in self.queue:  # every worker died before these were handed out
            self.fail(index, f"not run: every worker process died{why}")

    def _answered(self, ref, worker, index) -> bool:
        """Take in what ``worker`` answered; whether it may get the next job now."""
        try:
            answer = ray.get(ref)
        except RayActorError as exc:
            if exc.actor_init_failed:  # it never started (nor will): its job waits for another
                self.lost = str(exc).splitlines()[-1].strip() or died(exc)
                if index is not None:
                    self.queue.appendleft(index)
                return False
            if index is None:  # it died again before it could take a job: let it go
                self.lost = died(exc)
                return False
            self._retry(index, died(exc))
            self.pending[worker.ready.remote()] = (worker, None)  # back once Ray restarted it
            return False
        if index is not None:
            rows, reason = answer
            extra = {"retries": self.deaths[index]} if index in self.deaths else {}
            for result in rows:
                self.emit(index, {**result, **extra})
            if reason is not None:
                self.fail(index, reason, **extra)
        return True

    def _retry(self, index: int, reason: str) -> None:
        tries = self.deaths.setdefault(index, [])
        tries.append(reason)
        if len(tries) > self.retries:
            self.fail(index, f"{reason} on each of {len(tries)} tries", retries=tries[:-1])
            return
        self.queue.appendleft(index)
        note = f"job {index}: {reason}; running it again ({len(tries)} of {self.retries})"
        tqdm.write(note, file=sys.stderr)
