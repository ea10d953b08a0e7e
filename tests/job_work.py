"""Work for the job runner's tests, in a module of its own: the local pool's spawned workers and
Ray's actors import it by name to run it."""

import os
import signal
import time
from pathlib import Path
from typing import ClassVar

from fourdvla.jobs import row


def where(job, resources):
    return row("written", job=job, pid=os.getpid())


def die_on(job, resources):
    if job == "die":
        os._exit(3)  # as a crash in the simulator's C code: no exception, no cleanup
    return row("written", job=job)


def raise_on(job, resources):
    if job.startswith("raise"):
        raise RuntimeError(f"boom on {job}")
    return row("written", job=job)


class Env:
    """Counts its constructions and closes in this process."""

    made = 0
    closed: ClassVar[list[int]] = []

    def __init__(self, key):
        Env.made += 1
        self.key, self.serial = key, Env.made

    def close(self):
        Env.closed.append(self.serial)


def use_env(job, resources):
    """Job "x" or "raise-x" uses the environment keyed "x"; "raise-..." then raises."""
    key = job.removeprefix("raise-")
    env = resources.get("env", key, lambda: Env(key))
    if job.startswith("raise"):
        raise RuntimeError("the simulator broke")
    return row("written", job=job, serial=env.serial)


def two_rows(job, resources):
    yield row("written", job=job, part=0)
    yield row("skipped", "the second half is refused", job=job, part=1)


def wait_for(job, resources, folder):
    """Job "first" returns only once job "second"'s row has reached the runner (its ``on_row``
    leaves the file "second" in ``folder``): the rows arrive in the other order."""
    if job == "first":
        deadline = time.time() + 60
        while not (Path(folder) / "second").exists() and time.time() < deadline:
            time.sleep(0.05)
    return row("written", job=job)


def kill_once(job, resources, folder):
    """Job "die-once" kills its own process the first time it runs, "die" every time: as the
    OOM killer or a lost node would, with no exception and no cleanup."""
    marker = Path(folder) / job
    if job == "die" or (job == "die-once" and not marker.exists()):
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return row("written", job=job)


class Unpicklable:
    """Work that cannot be rebuilt in a worker (as on a node without the package)."""

    def __reduce__(self):
        return (_refuse, ())


def _refuse():
    raise ImportError("no module named fourdvla on this node")


class Converter:
    """A small episode per source, the same for the same source in any process; "bad" is
    refused with a reason; the first time it meets ``kill_at`` it kills its own process instead
    (a node lost mid-shard)."""

    def __init__(self, folder, kill_at=None):
        self.folder, self.kill_at = str(folder), kill_at

    def name(self, source):
        return source

    def __call__(self, source):
        marker = Path(self.folder) / f"killed-{source}"
        if source == self.kill_at and not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        if source == "bad":
            raise ValueError("a reason")
        from helpers import make_episode  # torch: only the converter's workers need it

        return make_episode(steps=4, seed=ord(source[0]), views=("agentview",)), {}
