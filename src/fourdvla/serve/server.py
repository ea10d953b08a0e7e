"""``fourdvla serve``: a policy server for real robots.

- Websocket at ``/``, speaking the openpi policy-server protocol: on connect the server sends a
  msgpack metadata dict; each request is a msgpack observation (the project's contract, numpy
  arrays as in ``fourdvla.serve.wire``), each reply ``{"actions", "server_timing"}``; an error comes
  back as a text frame, then the connection closes. A request ``{"reset": True}`` starts a new
  episode on that connection (a new connection is one too); an observation with
  ``"observe": True`` only joins the history (the steps that execute the rest of a predicted
  chunk) and is answered ``{"observed": True, "server_timing"}``.
- ``POST /act`` in the OpenVLA style (json-numpy), for scripts: the observation plus an optional
  ``session_id`` (episode state per id), ``reset`` and ``observe``; the reply is
  ``{"actions": ...}`` (or ``{"observed": true}``; a body with ``reset`` and no observation is
  answered ``{"reset": true}``).
- ``GET /healthz`` answers ``OK``, or 503 once the batcher has stopped.

Every websocket connection and every HTTP session id has its own ``FourDVLAPolicy``: its own
window of frames, memory bank and cached history features. Steps that arrive together, from any
sessions, are run as one batched forward pass (``max_batch``, ``max_wait_ms``). Bound to
127.0.0.1 by default; any other address requires an API key, which every connection and request
must present (``Authorization: Api-Key <key>``). Messages over ``max_message_bytes``, images
over ``max_image_side`` pixels and observations that break the contract are answered with an
error; they never disturb other sessions. A failure in the model (say, out of GPU memory) is an
error reply to the requests it hit; the batcher carries on with the next ones.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import queue
import signal
import threading
import time
import traceback
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass

import json_numpy  # writes the replies; the bodies are read strictly (wire.from_json)
import numpy as np
from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from fourdvla.observation import ACTION_DIM
from fourdvla.policy import FourDVLAPolicy, encode_pending, predict
from fourdvla.serve import wire

LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1"}
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServeConfig:
    """Server settings. ``api_key`` is required unless ``host`` is a loopback address."""

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_batch: int = 8
    max_wait_ms: float = 5.0
    max_message_bytes: int = 32 << 20
    max_image_side: int = 2048
    max_http_sessions: int = 64

    def __post_init__(self):
        if self.host not in LOCAL_HOSTS and not self.api_key:
            raise ValueError(
                f"host: binding {self.host!r} exposes the robot to the network; pass an API key "
                "(--api-key or FOURDVLA_API_KEY)"
            )
        if self.max_batch < 1 or self.max_wait_ms < 0:
            raise ValueError("max_batch must be >= 1 and max_wait_ms >= 0")


def check_sizes(observation, limit: int) -> None:
    """Refuse images larger than ``limit`` pixels on a side before any work is done."""
    cameras = observation.get("cameras") if isinstance(observation, dict) else None
    if not isinstance(cameras, dict):
        return  # the contract check names the problem
    for name, camera in cameras.items():
        if not isinstance(camera, dict):
            continue
        for key in ("rgb", "depth"):
            value = camera.get(key)
            if isinstance(value, np.ndarray) and value.ndim >= 2 and max(value.shape[:2]) > limit:
                raise ValueError(
                    f"cameras[{name!r}][{key!r}]: {value.shape[0]}x{value.shape[1]} is over the "
                    f"server's limit of {limit} pixels a side"
                )


class Batcher:
    """Runs the steps of many sessions: those waiting together share one forward pass.

    The model runs on its own thread (the main one under ``serve``), so the event loop keeps
    serving connections meanwhile.
    """

    def __init__(
        self,
        model,
        max_batch: int,
        max_wait_ms: float,
        executor: Executor | None = None,
        keep_sizes: int = 1000,
    ):
        self.model = model
        self.max_batch, self.max_wait = max_batch, max_wait_ms / 1e3
        self.queue: asyncio.Queue | None = None
        self.task: asyncio.Task | None = None  # held here: the loop keeps only a weak reference
        self.executor = executor or model_thread()
        # The sizes of the last ``keep_sizes`` batches (for tests and benchmarks), bounded as
        # a server runs for days.
        self.batch_sizes: deque[int] = deque(maxlen=keep_sizes)

    @property
    def alive(self) -> bool:
        """False once the batching task has ended (it only ends when the server stops)."""
        return self.task is None or not self.task.done()

    async def step(self, policy, observation) -> tuple[np.ndarray, dict]:
        if self.task is None:
            self.queue = asyncio.Queue()
            self.task = asyncio.get_running_loop().create_task(self._run())
        if self.task.done():
            raise RuntimeError("the policy server's batcher has stopped; see the server's log")
        future = asyncio.get_running_loop().create_future()
        await self.queue.put((policy, observation, future, time.perf_counter()))
        return await future

    async def observe(self, policy, observation) -> dict:
        """Take a frame into the session's history without predicting (chunk execution)."""
        tick = time.perf_counter()
        await asyncio.get_running_loop().run_in_executor(self.executor, policy.observe, observation)
        return {"observe_ms": 1e3 * (time.perf_counter() - tick)}

    async def _run(self) -> None:
        batch: list = []
        try:
            while True:
                await self._gather(batch)
                try:
                    await self._serve(batch)
                except Exception as exc:  # fail this batch, serve the next
                    log.exception("a batch of %d steps failed", len(batch))
                    _fail(batch, exc)
                batch = []
        finally:
            # Cancelled (the server stops) or a BaseException: nobody may wait forever.
            while not self.queue.empty():
                batch.append(self.queue.get_nowait())
            _fail(batch, RuntimeError("the policy server's batcher stopped"))

    async def _gather(self, batch: list) -> None:
        """Fill ``batch`` (the caller's, so that a cancelled gather loses no step)."""
        loop = asyncio.get_running_loop()
        batch.append(await self.queue.get())
        # Everything already waiting (it queued while the model was busy) joins at once;
        # then up to max_wait for more.
        while len(batch) < self.max_batch and not self.queue.empty():
            batch.append(self.queue.get_nowait())
        deadline = loop.time() + self.max_wait
        while len(batch) < self.max_batch and deadline > loop.time():
            try:
                batch.append(await asyncio.wait_for(self.queue.get(), deadline - loop.time()))
            except TimeoutError:
                break

    async def _serve(self, batch: list) -> None:
        loop = asyncio.get_running_loop()
        results = await loop.run_in_executor(self.executor, self._forward, batch)
        for (_, _, future, _), result in zip(batch, results, strict=True):
            if future.done():
                continue
            if isinstance(result, Exception):
                future.set_exception(result)
            else:
                future.set_result(result)
        # The replies go out now; the new frames' history encodes (needed from each
        # session's next step on) run meanwhile, batched, before the next batch.
        policies = list({id(p): p for p, *_ in batch}.values())
        try:
            await loop.run_in_executor(self.executor, encode_pending, self.model, policies)
        except Exception:  # e.g. out of GPU memory
            # encode_pending stores features only once all are computed, so the frames stay
            # pending: each session's next step encodes its own again (FourDVLAPolicy._push),
            # and if that fails too, the error goes to that session's request.
            log.exception("encoding the history frames of %d sessions failed", len(policies))

    def _forward(self, batch) -> list:
        """Prepare each session's step (errors stay with their session), one forward, finish."""
        tick = time.perf_counter()
        results: list = [None] * len(batch)
        samples, owners = [], []
        for i, (policy, observation, _, _) in enumerate(batch):
            try:
                samples.append(policy.prepare(observation))
                owners.append(i)
            except Exception as exc:  # noqa: BLE001 - the error goes back to that client only
                results[i] = exc
        prepared = time.perf_counter()
        if samples:
            try:
                predictions = predict(self.model, samples)
            except Exception as exc:  # noqa: BLE001
                predictions = [exc] * len(samples)
            done = time.perf_counter()
            for i, prediction in zip(owners, predictions, strict=True):
                if isinstance(prediction, Exception):
                    results[i] = prediction
                    continue
                timing = {
                    "infer_ms": 1e3 * (done - prepared),
                    "prepare_ms": 1e3 * (prepared - tick),
                    "queue_ms": 1e3 * (tick - batch[i][3]),
                    "batch_size": len(samples),
                }
                try:
                    results[i] = (batch[i][0].finish(prediction), timing)
                except Exception as exc:  # noqa: BLE001 - that request's error only
                    results[i] = exc
            self.batch_sizes.append(len(samples))
        return results


def _fail(batch: list, exc: BaseException) -> None:
    """Answer the steps of ``batch`` still waiting with ``exc``."""
    for _, _, future, _ in batch:
        if not future.done():
            future.set_exception(exc)


def metadata(model) -> dict:
    cfg = model.config
    return {
        "server": "fourdvla",
        "protocol": "openpi websocket (msgpack-numpy)",
        "views": list(cfg.views),
        "action": "[dx, dy, dz, droll, dpitch, dyaw, gripper], robot base frame, "
        "gripper 0 open / 1 closed",
        "action_shape": [ACTION_DIM] if cfg.chunk == 1 else [cfg.chunk, ACTION_DIM],
        "current_size": list(cfg.current_size),
        "history_size": list(cfg.history_size),
        "window": cfg.window,
        "num_frames": cfg.num_frames,
        "normalization": None
        if model.processor.normalizer is None
        else model.processor.normalizer.mode,
        "reset": "send {'reset': True} to start a new episode on this connection",
    }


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


def create_app(model, config: ServeConfig, executor: Executor | None = None):
    """The FastAPI application serving ``model``, run on ``executor`` (the thread that loaded it;
    see ``serve``). (FastAPI reads the endpoints' annotations, so ``Request`` and ``WebSocket``
    are imported at module level.)"""
    app = FastAPI(title="fourdvla policy server")
    batcher = Batcher(model, config.max_batch, config.max_wait_ms, executor)
    info = metadata(model)
    sessions = _HttpSessions(model, config.max_http_sessions)
    app.state.batcher = batcher

    @app.get("/healthz")
    async def healthz():
        if not batcher.alive:
            return PlainTextResponse("the batcher has stopped", status_code=503)
        return PlainTextResponse("OK")

    @app.websocket("/")
    async def websocket(ws: WebSocket):
        if not _authorised(config, ws.headers):
            await ws.close(code=1008, reason="missing or wrong API key")
            return
        await ws.accept()
        await ws.send_bytes(wire.pack(info))
        await _websocket_episode(ws, FourDVLAPolicy(model), batcher, config)

    @app.post("/act")
    async def act(request: Request):
        if not _authorised(config, request.headers):
            return JSONResponse({"error": "missing or wrong API key"}, status_code=401)
        size = int(request.headers.get("content-length") or 0)
        if size > config.max_message_bytes:
            return JSONResponse(
                {"error": f"body of {size} bytes is over the limit"}, status_code=413
            )
        try:
            return await _act(await request.body(), sessions, batcher, config)
        except Exception as exc:  # noqa: BLE001 - a bad request is answered, never fatal
            status = 400 if isinstance(exc, ValueError) else 500
            return JSONResponse({"error": f"{type(exc).__name__}: {exc}"}, status_code=status)

    return app


def _authorised(config: ServeConfig, headers) -> bool:
    if not config.api_key:
        return True
    given = headers.get("authorization", "")
    return hmac.compare_digest(given.encode(), f"Api-Key {config.api_key}".encode())


async def _websocket_episode(ws: WebSocket, policy, batcher: Batcher, config: ServeConfig):
    """Answer one websocket connection's messages until it closes or sends something wrong."""
    while True:
        try:
            message = await ws.receive()
        except WebSocketDisconnect:
            return
        if message["type"] == "websocket.disconnect":
            return
        try:
            data = message.get("bytes")
            if data is None:
                raise wire.WireError("expected a binary msgpack message, got text")
            observation = wire.unpack(data, config.max_message_bytes)
            if isinstance(observation, dict) and observation.get("reset"):
                policy.reset()
                if "cameras" not in observation:
                    await ws.send_bytes(wire.pack({"reset": True}))
                    continue
            check_sizes(observation, config.max_image_side)
            if isinstance(observation, dict) and observation.get("observe"):
                timing = await batcher.observe(policy, observation)
                await ws.send_bytes(wire.pack({"observed": True, "server_timing": timing}))
                continue
            actions, timing = await batcher.step(policy, observation)
            await ws.send_bytes(wire.pack({"actions": actions, "server_timing": timing}))
        except Exception as exc:  # noqa: BLE001 - errors go to this client; others carry on
            text = f"{type(exc).__name__}: {exc}"
            if not isinstance(exc, ValueError):
                text += "\n" + traceback.format_exc(limit=3)
            try:
                await ws.send_text(text)
                await ws.close(code=1011 if not isinstance(exc, ValueError) else 1003)
            except Exception:  # noqa: BLE001 - the client may be gone already
                pass
            return


class _HttpSessions:
    """The policies of HTTP session ids; past ``limit`` the least recently used is dropped."""

    def __init__(self, model, limit: int):
        self.model, self.limit = model, limit
        self._policies: OrderedDict[str, FourDVLAPolicy] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, session: str) -> FourDVLAPolicy:
        with self._lock:
            policy = self._policies.pop(session, None) or FourDVLAPolicy(self.model)
            self._policies[session] = policy  # most recently used last
            while len(self._policies) > self.limit:
                self._policies.popitem(last=False)
        return policy


async def _act(
    body: bytes, sessions: _HttpSessions, batcher: Batcher, config: ServeConfig
) -> Response:
    """The reply to one POST /act body; ValueError for a bad request."""
    if len(body) > config.max_message_bytes:
        raise ValueError(f"body of {len(body)} bytes is over the limit")
    payload = wire.from_json(body)
    if not isinstance(payload, dict):
        raise ValueError("body must be a JSON object")
    policy = sessions.get(str(payload.get("session_id", "default")))
    if payload.get("reset"):
        policy.reset()
        if "cameras" not in payload and "image" not in payload:
            return JSONResponse({"reset": True})  # a reset on its own, as on websockets
    observation = _from_http(payload, sessions.model.config.views)
    check_sizes(observation, config.max_image_side)
    if payload.get("observe"):
        reply = {"observed": True, "server_timing": await batcher.observe(policy, observation)}
    else:
        actions, timing = await batcher.step(policy, observation)
        reply = {"actions": actions, "server_timing": timing}
    return Response(json_numpy.dumps(reply), media_type="application/json")


def _from_http(payload: dict, views) -> dict:
    """The contract observation from a /act body: either the contract's own form
    (``instruction`` + ``cameras``), or OpenVLA's flat form for one view (``image`` plus
    ``depth``, ``K``, ``cam_to_base`` and ``instruction``)."""
    if "cameras" in payload:
        return {k: payload[k] for k in ("instruction", "cameras", "state") if k in payload}
    if "image" in payload:
        if len(views) != 1:
            raise ValueError(f"image: this model needs cameras {list(views)}; send 'cameras'")
        camera = {"rgb": payload["image"]}
        for key in ("depth", "K", "cam_to_base"):
            if key in payload:
                camera[key] = payload[key]
        return {"instruction": payload.get("instruction"), "cameras": {views[0]: camera}}
    raise ValueError("body: needs 'cameras' (or 'image' for a one-view model) and 'instruction'")


def serve(load_model: Callable[[], object], config: ServeConfig) -> None:
    """Load the model with ``load_model()`` and serve it until interrupted (Ctrl-C, SIGTERM).

    The main thread loads the model and then runs every forward pass and history encode
    (``MainThreadExecutor``); the HTTP / websocket server runs its event loop on a second thread.
    """
    import uvicorn  # the serve extra; only running a server needs it

    model = load_model()
    executor = MainThreadExecutor()
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(model, config, executor),
            host=config.host,
            port=config.port,
            ws_max_size=config.max_message_bytes,
            log_level="info",
        )
    )
    http = threading.Thread(target=server.run, name="fourdvla-http", daemon=True)

    def stop(*_):
        server.should_exit = True

    signal.signal(signal.SIGTERM, stop)
    http.start()
    try:
        executor.run_until(lambda: not http.is_alive())
    except KeyboardInterrupt:
        pass
    finally:
        stop()
        http.join(timeout=10)
