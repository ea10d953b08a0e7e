"""The batcher: the steps of many sessions that wait together share one forward pass.

One guilty request fails alone: a batch whose forward raises is retried sample by sample, and a
step that fails, times out or whose client has gone is undone in its session
(``FourDVLAPolicy.discard``), so it leaves no frame in the history. Observes (a frame that only
joins the history) wait in the same queue under the same rules. The queue is bounded
(``Unavailable`` past it) and every step has a deadline. Anonymous steps and observes (HTTP
requests without a session, which anyone can send in any number) may fill only half the queue,
are served after the steps of sessions and never share their batch: each runs alone, between
the sessions' batches, so a flood of them neither refuses a robot nor makes its forward pass
larger; and their frames are never encoded as history (nobody steps that episode again).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import queue
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from fourdvla.policy import FourDVLAPolicy, encode_pending, predict

log = logging.getLogger(__name__)


class Unavailable(RuntimeError):
    """The server cannot take this request now (queue full, shutting down); retry later."""


@dataclass
class _Step:
    policy: FourDVLAPolicy
    observation: dict
    future: asyncio.Future
    queued: float  # time.perf_counter() when it arrived
    anonymous: bool = False
    observe: bool = False  # only joins the history (FourDVLAPolicy.observe)


class Batcher:
    """Runs the steps of many sessions: those waiting together share one forward pass.

    The model runs on its own thread (the main one under ``serve``), so the event loop keeps
    serving connections meanwhile. ``max_queue`` steps may wait; each is answered or abandoned
    within ``timeout_s`` seconds.
    """

    def __init__(
        self,
        model,
        max_batch: int,
        max_wait_ms: float,
        executor: Executor | None = None,
        keep_sizes: int = 1000,
        max_queue: int = 64,
        timeout_s: float = 30.0,
    ):
        self.model = model
        self.max_batch, self.max_wait = max_batch, max_wait_ms / 1e3
        self.max_queue, self.timeout_s = max_queue, timeout_s
        self.queue: asyncio.PriorityQueue | None = None  # (anonymous, arrival, _Step)
        self._arrivals = itertools.count()
        self.anonymous_queued = 0
        self.task: asyncio.Task | None = None  # held here: the loop keeps only a weak reference
        self.executor = executor or model_thread()
        # The sizes of the last ``keep_sizes`` batches (for tests and benchmarks), bounded as
        # a server runs for days.
        self.batch_sizes: deque[int] = deque(maxlen=keep_sizes)
        self.in_flight = 0  # steps and observes accepted and not answered yet
        self.closing = False  # set on shutdown: requests in flight finish, new ones are refused

    @property
    def alive(self) -> bool:
        """False once the batching task has ended (it only ends when the server stops)."""
        return self.task is None or not self.task.done()

    def _admit(self, anonymous: bool = False) -> None:
        if self.closing:
            raise Unavailable("the policy server is shutting down")
        if self.task is not None and self.task.done():
            raise Unavailable("the policy server's batcher has stopped; see the server's log")
        if self.queue is not None and self.queue.qsize() >= self.max_queue:
            raise Unavailable(f"the server has {self.max_queue} steps queued; retry later")
        if anonymous and self.anonymous_queued >= self.max_queue // 2:
            raise Unavailable(
                f"the server has {self.anonymous_queued} steps without a session queued; retry "
                "later, or open a session"
            )

    async def step(self, policy, observation, anonymous: bool = False) -> tuple[np.ndarray, dict]:
        """One step of ``policy``'s episode (``anonymous``: a one-off, served after the
        sessions' steps). Cancelling the awaiting task (its client left) drops the step, or
        undoes it if the model had already run it."""
        return await self._submit(_Step(policy, observation, None, 0.0, anonymous))

    async def observe(self, policy, observation, anonymous: bool = False) -> dict:
        """Take a frame into the session's history without predicting (chunk execution): queued,
        bounded, given a deadline and undone on cancellation as a step is."""
        return await self._submit(_Step(policy, observation, None, 0.0, anonymous, observe=True))

    async def _submit(self, step: _Step):
        if self.task is None:
            self.queue = asyncio.PriorityQueue()
            self.task = asyncio.get_running_loop().create_task(self._run())
        self._admit(step.anonymous)
        step.future = asyncio.get_running_loop().create_future()
        step.queued = time.perf_counter()
        self.in_flight += 1
        try:
            self.queue.put_nowait((step.anonymous, next(self._arrivals), step))
            self.anonymous_queued += step.anonymous
            async with asyncio.timeout(self.timeout_s):
                return await step.future  # a timeout or a cancellation cancels the future too
        except TimeoutError:
            raise TimeoutError(f"no reply within the server's {self.timeout_s} s") from None
        finally:
            self.in_flight -= 1

    async def idle(self) -> None:
        """Return once no step or observe is in flight."""
        while self.in_flight:
            await asyncio.sleep(0.02)

    async def _run(self) -> None:
        batch: list[_Step] = []
        try:
            while True:
                await self._gather(batch)
                try:
                    await self._serve([s for s in batch if not s.future.done()])
                except Exception as exc:  # fail this batch, serve the next
                    log.exception("a batch of %d steps failed", len(batch))
                    _fail(batch, exc)
                batch = []
        finally:
            # Cancelled (the server stops) or a BaseException: nobody may wait forever.
            while not self.queue.empty():
                batch.append(self._taken(self.queue.get_nowait()))
            _fail(batch, Unavailable("the policy server's batcher stopped"))

    async def _gather(self, batch: list) -> None:
        """Fill ``batch`` (the caller's, so that a cancelled gather loses no step): the sessions'
        steps waiting, or one anonymous step when none is (the queue sorts them last)."""
        loop = asyncio.get_running_loop()
        batch.append(self._taken(await self.queue.get()))
        if batch[0].anonymous:
            return
        # Everything already waiting (it queued while the model was busy) joins at once;
        # then up to max_wait for more.
        deadline = loop.time() + self.max_wait
        while len(batch) < self.max_batch:
            if self.queue.empty():
                if deadline <= loop.time():
                    return
                try:
                    item = await asyncio.wait_for(self.queue.get(), deadline - loop.time())
                except TimeoutError:
                    return
            else:
                item = self.queue.get_nowait()
            if item[-1].anonymous:  # no session step waits: this one waits for its own batch
                self.queue.put_nowait(item)
                return
            batch.append(self._taken(item))

    def _taken(self, item: tuple) -> _Step:
        step = item[-1]
        self.anonymous_queued -= step.anonymous
        return step

    async def _serve(self, batch: list[_Step]) -> None:
        if not batch:
            return
        loop = asyncio.get_running_loop()
        results = await loop.run_in_executor(self.executor, self._forward, batch)
        for step, result in zip(batch, results, strict=True):
            if isinstance(result, Exception):
                if not step.future.done():
                    step.future.set_exception(result)
            elif step.future.done():  # abandoned while the model ran it: undo it
                step.policy.discard()
            else:
                step.future.set_result(result)
        # The replies go out now; the new frames' history encodes (needed from each
        # session's next step on) run meanwhile, batched, before the next batch.
        policies = list({id(s.policy): s.policy for s in batch if not s.anonymous}.values())
        try:
            await loop.run_in_executor(self.executor, encode_pending, self.model, policies)
        except Exception:  # e.g. out of GPU memory
            # encode_pending stores features only once all are computed, so the frames stay
            # pending: each session's next step encodes its own again (FourDVLAPolicy._push),
            # and if that fails too, the error goes to that session's request.
            log.exception("encoding the history frames of %d sessions failed", len(policies))

    def _forward(self, batch: list[_Step]) -> list:
        """Prepare each session's step (errors stay with their session), one forward, finish.
        A failed step is undone in its session."""
        tick = time.perf_counter()
        results: list = [None] * len(batch)
        samples, owners = [], []
        for i, step in enumerate(batch):
            try:
                if step.observe:
                    step.policy.observe(step.observation)  # changes nothing on error
                    results[i] = {"observe_ms": 1e3 * (time.perf_counter() - step.queued)}
                    continue
                samples.append(step.policy.prepare(step.observation))  # undoes itself on error
                owners.append(i)
            except Exception as exc:  # noqa: BLE001 - the error goes back to that client only
                results[i] = exc
        prepared = time.perf_counter()
        if not samples:
            return results
        predictions = _predict_each_alone_on_failure(self.model, samples)
        done = time.perf_counter()
        for i, prediction in zip(owners, predictions, strict=True):
            step = batch[i]
            try:
                if isinstance(prediction, Exception):
                    raise prediction
                actions = step.policy.finish(prediction)
            except Exception as exc:  # noqa: BLE001 - that request's error only
                step.policy.discard()
                results[i] = exc
                continue
            timing = {
                "infer_ms": 1e3 * (done - prepared),
                "prepare_ms": 1e3 * (prepared - tick),
                "queue_ms": 1e3 * (tick - step.queued),
                "batch_size": len(samples),
            }
            results[i] = (actions, timing)
        self.batch_sizes.append(len(samples))
        return results


def _predict_each_alone_on_failure(model, samples: list) -> list:
    """``predict`` over ``samples``; if the batch fails, each sample alone, so that one bad
    sample (a malformed prompt, say) fails only its own request. Failures are returned."""
    try:
        return predict(model, samples)
    except Exception as exc:  # noqa: BLE001
        if len(samples) == 1:
            return [exc]
        log.warning("a batch of %d failed (%s); running its samples one by one", len(samples), exc)
    predictions: list = []
    for sample in samples:
        try:
            predictions += predict(model, [sample])
        except Exception as exc:  # noqa: BLE001 - that sample's request only
            predictions.append(exc)
    return predictions


def _fail(batch: list[_Step], exc: BaseException) -> None:
    """Answer the steps of ``batch`` still waiting with ``exc``."""
    for step in batch:
        if not step.future.done():
            step.future.set_exception(exc)


def model_thread() -> ThreadPoolExecutor:
    """One thread for the model (tests and embedding; ``serve`` runs it on the main thread)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="fourdvla-model")


class MainThreadExecutor(Executor):
    """Runs the submitted calls, one at a time, on the thread that calls ``run_until``.

    ``serve`` gives the model the main thread: on CPU a step took about three times as long on
    any other thread here (``benchmarks/model_thread.py``: 29.3 ms against 86.8 ms with two
    OpenMP threads on two cores; equal with one OpenMP thread).
    """

    def __init__(self):
        self._calls: queue.SimpleQueue = queue.SimpleQueue()

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        self._calls.put((future, fn, args, kwargs))
        return future

    def run_until(self, done: Callable[[], bool], poll_s: float = 0.1) -> None:
        """Run calls as they come until ``done()`` (checked every ``poll_s`` when idle)."""
        while not done():
            try:
                future, fn, args, kwargs = self._calls.get(timeout=poll_s)
            except queue.Empty:
                continue
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting request
                future.set_exception(exc)
