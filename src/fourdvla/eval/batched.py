"""One model for every simulator worker: the evaluation's batched path (a GPU behind CPU
simulators, ``EvalSettings.batched``).

``ModelHost`` holds the model in the evaluating process and one ``FourDVLAPolicy`` per connected
worker (its window of frames, memory bank and cached history features, as ``fourdvla serve``
keeps one per session). The workers run only the simulator; each one's ``HostedPolicy`` sends its
observations over a local socket (``multiprocessing.connection``, authenticated with a random
key, pickled numpy arrays). The steps that wait together, from any workers, run as one forward
pass (``policy.predict`` over several episodes), then the new frames' history encodes as one
vision pass (``policy.encode_pending``), so a worker gets the actions its own policy would have
given it in process, as the server's sessions do.

A step that fails (a malformed observation, the model raising) is answered with its error, and
the worker records that episode as crashed; the host goes on with the others.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client, Connection, Listener, wait

import numpy as np

from fourdvla.eval.remote import ClientPolicy
from fourdvla.policy import FourDVLAPolicy, encode_pending, predict

POLL_S = 0.05  # how often the serving loop looks for newly connected workers
REPLY_TIMEOUT_S = 600.0  # a worker's wait for one answer: a stuck host crashes its episodes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HostAddress:
    """Where a worker finds the host (picklable: it travels to spawned workers), and what the
    hosted model needs of it: its chunk and whether it reads the frames between predictions."""

    address: str
    authkey: bytes = field(repr=False)
    chunk: int
    needs_every_frame: bool


@dataclass
class HostStats:
    """What the host did in one evaluation: steps answered, forward passes (batches), and the
    seconds spent preparing inputs (on the host's CPU), in the forward passes and in the history
    encodes after them."""

    steps: int = 0
    batches: int = 0
    largest_batch: int = 0
    prepare_s: float = 0.0
    predict_s: float = 0.0
    encode_s: float = 0.0

    def to_dict(self) -> dict:
        return {**asdict(self), "mean_batch": self.steps / self.batches if self.batches else 0.0}


class ModelHost:
    """Serves ``model`` to the workers that connect, until ``close`` (a context manager).

    ``max_wait_ms``: once a step arrives, how long the host waits for the other workers' steps
    before it runs the batch (never longer than until every connected worker has one waiting).
    """

    def __init__(self, model, max_wait_ms: float = 5.0):
        self.model = model
        self.max_wait = max_wait_ms / 1e3
        self.stats = HostStats()
        authkey = secrets.token_bytes(32)
        self._listener = Listener(family="AF_UNIX", authkey=authkey)
        config = model.config
        probe = FourDVLAPolicy(model)
        self.address = HostAddress(
            self._listener.address, authkey, config.chunk, probe.needs_every_frame
        )
        self._sessions: dict[Connection, FourDVLAPolicy] = {}
        self._joined: list[Connection] = []
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._threads = [
            threading.Thread(target=self._accept, name="fourdvla-host-accept", daemon=True),
            threading.Thread(target=self._serve, name="fourdvla-host-model", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def __enter__(self) -> ModelHost:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving: the sessions are closed, the socket removed."""
        self._closing.set()
        try:  # wake the accept thread (closing the socket does not end a blocked accept)
            Client(self.address.address, family="AF_UNIX", authkey=self.address.authkey).close()
        except OSError:
            pass
        self._listener.close()
        for thread in self._threads:
            thread.join(timeout=10)
        for conn in [*self._sessions, *self._joined]:
            conn.close()

    def _accept(self) -> None:
        while not self._closing.is_set():
            try:
                conn = self._listener.accept()
            except (OSError, EOFError, AuthenticationError):  # closed, or a stranger
                continue
            with self._lock:
                self._joined.append(conn)

    def _serve(self) -> None:
        while not self._closing.is_set():
            with self._lock:
                for conn in self._joined:
                    self._sessions[conn] = FourDVLAPolicy(self.model)
                self._joined.clear()
            try:
                steps = self._gather()
                if steps:
                    self._run_steps(steps)
            except Exception:  # a defect here must not leave every worker waiting forever
                log.exception("the evaluation's model host failed a round; it goes on")

    def _receive(self, conns: list[Connection], timeout: float) -> list[tuple]:
        """The requests of ``conns`` that arrive within ``timeout``; resets and observes are
        answered at once, steps are returned. A worker that has gone is forgotten."""
        steps = []
        for conn in wait(conns, timeout):
            try:
                op, observation = conn.recv()
            except (EOFError, OSError):
                self._sessions.pop(conn, None)
                conn.close()
                continue
            if op == "infer":
                steps.append((conn, observation))
            else:
                policy = self._sessions[conn]
                self._answer(conn, partial(self._other, op, policy, observation))
        return steps

    def _gather(self) -> list[tuple]:
        """Wait for a step; then, for up to ``max_wait``, for the steps of the other workers."""
        steps = self._receive(list(self._sessions), POLL_S)
        deadline = time.perf_counter() + self.max_wait
        while steps and len(steps) < len(self._sessions):
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            waiting = {conn for conn, _ in steps}
            steps += self._receive([c for c in self._sessions if c not in waiting], left)
        return steps

    @staticmethod
    def _other(op: str, policy: FourDVLAPolicy, observation) -> None:
        if op == "reset":
            policy.reset()
        elif op == "observe":
            policy.observe(observation)
        else:
            raise ValueError(f"unknown request {op!r}")

    @staticmethod
    def _answer(conn: Connection, work) -> None:
        """Send ``work()``'s value, or the error it raised."""
        try:
            reply = ("ok", work())
        except Exception as exc:  # noqa: BLE001 - the error goes to that worker's episode
            reply = ("error", type(exc).__name__, str(exc))
        try:
            conn.send(reply)
        except OSError:  # the worker has gone; _receive forgets it
            pass

    def _run_steps(self, steps: list[tuple]) -> None:
        """Prepare each step (an error stays with its worker), one forward pass, reply, then the
        history encodes of the new frames."""
        tick = time.perf_counter()
        ready, policies = [], []
        for conn, observation in steps:
            policy = self._sessions[conn]
            try:
                ready.append((conn, policy.prepare(observation)))  # undoes itself on error
                policies.append(policy)
            except Exception as exc:  # noqa: BLE001 - that worker's episode only
                self._answer(conn, _raiser(exc))
        prepared = time.perf_counter()
        try:
            predictions = predict(self.model, [sample for _, sample in ready]) if ready else []
        except Exception as exc:  # noqa: BLE001 - every step of the batch fails with it
            for (conn, _), policy in zip(ready, policies, strict=True):
                policy.discard()
                self._answer(conn, _raiser(exc))
            return
        predicted = time.perf_counter()
        for (conn, _), policy, prediction in zip(ready, policies, predictions, strict=True):
            self._answer(conn, lambda p=policy, x=prediction: {"actions": _finish(p, x)})
        try:
            encode_pending(self.model, policies)
        except Exception:  # e.g. out of GPU memory
            # The frames stay pending: each policy's next step encodes its own again
            # (FourDVLAPolicy._push), and if that fails too, its episode gets the error.
            log.exception("encoding the history frames of %d episodes failed", len(policies))
        self._count(len(ready), tick, prepared, predicted)

    def _count(self, batch: int, tick: float, prepared: float, predicted: float) -> None:
        stats = self.stats
        stats.steps += batch
        stats.batches += bool(batch)
        stats.largest_batch = max(stats.largest_batch, batch)
        stats.prepare_s += prepared - tick
        stats.predict_s += predicted - prepared
        stats.encode_s += time.perf_counter() - predicted


def _finish(policy: FourDVLAPolicy, prediction: np.ndarray) -> np.ndarray:
    """The step's actions; a step that cannot finish is undone in its episode."""
    try:
        return policy.finish(prediction)
    except Exception:
        policy.discard()
        raise


def _raiser(exc: Exception):
    def work():
        raise exc

    return work


class HostClient:
    """A worker's connection to the host: ``infer``, ``observe`` and ``reset`` of its session
    (the names of ``fourdvla.client.PolicyClient``'s)."""

    def __init__(self, address: HostAddress):
        self._conn = Client(address.address, family="AF_UNIX", authkey=address.authkey)

    def _call(self, op: str, observation=None):
        self._conn.send((op, observation))
        if not self._conn.poll(REPLY_TIMEOUT_S):
            raise TimeoutError(f"the model host did not answer within {REPLY_TIMEOUT_S:g} s")
        status, *value = self._conn.recv()
        if status == "ok":
            return value[0]
        kind, text = value
        raise (ValueError if kind == "ValueError" else RuntimeError)(f"{kind}: {text}")

    def infer(self, observation: dict) -> dict[str, np.ndarray]:
        return self._call("infer", observation)

    def observe(self, observation: dict) -> None:
        self._call("observe", observation)

    def reset(self) -> None:
        self._call("reset")

    def close(self) -> None:
        self._conn.close()


def hosted_policy(address: HostAddress, execute: int = 1) -> ClientPolicy:
    """A worker's policy: ``FourDVLAPolicy``'s ``reset`` and ``act``, the model in the host."""
    return ClientPolicy(HostClient(address), address.chunk, address.needs_every_frame, execute)
