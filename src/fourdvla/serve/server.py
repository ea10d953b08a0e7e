"""``fourdvla serve``: a policy server for real robots.

- Websocket at ``/``, speaking the openpi policy-server protocol: on connect the server sends a
  msgpack metadata dict; each request is a msgpack observation (the project's contract, numpy
  arrays as in ``fourdvla.serve.wire``), each reply ``{"actions", "server_timing"}``; an error comes
  back as a text frame, then the connection closes (1003 a bad request, 1013 the server is busy
  or shutting down, 1011 a timeout or a failure in the model, a non-finite action among them:
  ``NonFiniteAction``, logged, and the step undone). A request ``{"reset": True}``
  starts a new episode on that connection (a new connection is one too); an observation with
  ``"observe": True`` only joins the history (the steps that execute the rest of a predicted
  chunk) and is answered ``{"observed": True, "server_timing"}``. A connection that closes while
  its step runs cancels the step; one silent for ``ws_idle_s`` is closed.
- ``POST /sessions`` opens an HTTP session and answers ``{"session_id"}``, a token only its
  holder knows (``fourdvla.serve.sessions``). ``POST /act`` in the OpenVLA style (json-numpy),
  for scripts: the observation plus ``session_id`` (without one, the step is a new episode and
  nothing is kept, and it waits behind the sessions' steps), ``reset`` and ``observe``; the
  reply is ``{"actions": ...}`` (or ``{"observed": true}``; a body with ``reset`` and no
  observation is answered ``{"reset": true}``). A client that hangs up before the reply
  cancels its step.
- ``--adapter`` (``fourdvla.serve.adapters``) makes the websocket speak openpi's LIBERO harness
  or ``/act`` OpenVLA's ``deploy.py``; ``--cameras`` fills in the calibration a request leaves
  out (``fourdvla.calibration``); ``--record`` writes every session's episodes
  (``fourdvla.serve.record``).
- ``GET /healthz`` (liveness) answers ``OK``, or 503 once the batcher has stopped; ``GET
  /readyz`` (readiness) is 503 also while the model thread does not answer within
  ``ready_timeout_s`` or the server is shutting down. No API documentation is served.

Every websocket connection and every HTTP session has its own ``FourDVLAPolicy``: its own window
of frames, memory bank and cached history features. Steps that arrive together, from any
sessions, are run as one batched forward pass (``fourdvla.serve.batcher``). What a request may
cost is bounded before it is queued (``fourdvla.serve.limits``), and who may connect, and for how
long, before it reaches the application (``fourdvla.serve.transport``); every limit is a field of
``ServeConfig``. Errors name the request's problem, never the server's internals (those go to
the log). On SIGTERM every request in progress, counted from its first byte, is answered or
refused (HTTP 503, websocket close 1013) within ``shutdown_grace_s`` (``fourdvla.serve.drain``),
then it stops.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import threading
from collections.abc import Callable
from concurrent.futures import Executor

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from fourdvla.observation import ACTION_DIM
from fourdvla.policy import FourDVLAPolicy, NonFiniteAction
from fourdvla.serve import wire
from fourdvla.serve.adapters import Adapter, Native
from fourdvla.serve.batcher import Batcher, MainThreadExecutor, Unavailable, model_thread
from fourdvla.serve.config import LOCAL_HOSTS, ServeConfig
from fourdvla.serve.drain import Requests, drain
from fourdvla.serve.limits import Admission, BodyTooLarge, check_sizes
from fourdvla.serve.limits import read_body as _read_body
from fourdvla.serve.record import Recorder
from fourdvla.serve.sessions import EvictedSession, HttpSessions, UnknownSession
from fourdvla.serve.streams import HttpStreams, Stream
from fourdvla.serve.transport import Guard, uvicorn_config

__all__ = [
    "LOCAL_HOSTS",
    "Batcher",
    "MainThreadExecutor",
    "ServeConfig",
    "check_sizes",
    "create_app",
    "metadata",
    "model_thread",
    "serve",
]
log = logging.getLogger(__name__)


class ClientGone(Exception):
    """The HTTP client hung up before its reply."""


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
        # whether the frames between predictions are read (history, the absolute step code);
        # when not, a client executing a chunk need not send them
        "needs_every_frame": cfg.data_needs().num_frames > 1 or cfg.temporal == "absolute",
        "normalization": None
        if model.processor.normalizer is None
        else model.processor.normalizer.mode,
        "reset": "send {'reset': True} to start a new episode on this connection",
    }


def create_app(
    model,
    config: ServeConfig,
    executor: Executor | None = None,
    adapter: Adapter | None = None,
    recorder: Recorder | None = None,
    about: dict | None = None,
):
    """The FastAPI application serving ``model``, run on ``executor`` (the thread that loaded it;
    see ``serve``), speaking ``adapter``'s protocol (``fourdvla.serve.adapters``; the native one
    by default, which also applies its calibration); ``recorder`` writes every session's
    episodes; ``about`` joins the metadata (the checkpoint's identity). (FastAPI reads the
    endpoints' annotations, so ``Request`` and ``WebSocket`` are imported at module level.)"""
    adapter = adapter or Native(model)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        app.state.loop = asyncio.get_running_loop()  # for the shutdown, from the main thread
        yield
        if recorder is not None:  # after the connections closed: their episodes are queued
            await asyncio.get_running_loop().run_in_executor(None, recorder.close)

    app = FastAPI(
        title="fourdvla policy server",
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        lifespan=lifespan,
    )
    app.add_middleware(Guard, config=config)
    batcher = Batcher(
        model,
        config.max_batch,
        config.max_wait_ms,
        executor,
        max_queue=config.max_queue,
        timeout_s=config.request_timeout_s,
    )
    admission = Admission(model.processor, config, model.config.views)
    sessions = HttpSessions(model, config.max_http_sessions, config.session_idle_s)
    info = {**metadata(model), **adapter.metadata(), **(about or {})}
    streams = HttpStreams(adapter, recorder)
    requests = Requests()
    app.state.batcher, app.state.sessions, app.state.requests = batcher, sessions, requests

    @app.get("/healthz")
    async def healthz():
        if not batcher.alive:
            return PlainTextResponse("the batcher has stopped", status_code=503)
        return PlainTextResponse("OK")

    @app.get("/readyz")
    async def readyz():
        reason = await _not_ready(batcher, config.ready_timeout_s)
        if reason:
            return PlainTextResponse(reason, status_code=503)
        return PlainTextResponse("ready")

    @app.websocket("/")
    async def websocket(ws: WebSocket):
        requests.begin()  # until it closes: the drain waits for it to be answered and closed
        try:
            await ws.accept()
            await ws.send_bytes(wire.pack(info))
            recording = recorder and recorder.recording("websocket", adapter.views)
            stream = Stream(adapter, recording, "websocket")
            try:
                episode = FourDVLAPolicy(model), stream, batcher, admission
                await _websocket_episode(ws, *episode, config, requests.closing)
            finally:
                stream.close()
        finally:
            requests.end()

    @app.post("/sessions")
    async def open_session():
        try:
            return JSONResponse({"session_id": sessions.open()})
        except Unavailable as exc:
            return JSONResponse({"error": str(exc)}, status_code=503)

    @app.post("/act")
    async def act(request: Request):
        try:
            body = await _read_body(request, config.max_message_bytes, config.body_timeout_s)
        except (BodyTooLarge, TimeoutError) as exc:  # the rest of the body is never read
            return _http_error(exc, close=True)
        try:
            payload, observation = await admission(wire.from_json, body, adapter.http_observation)
            session = sessions.get(payload["session_id"]) if "session_id" in payload else None
            stream = streams.of(session.policy) if session is not None else Stream(adapter)
            reply = await _unless_client_leaves(
                request, _act(observation, session, stream, batcher)
            )
            return Response(adapter.http_body(payload, reply), media_type="application/json")
        except Exception as exc:  # noqa: BLE001 - a bad request is answered, never fatal
            return _http_error(exc)

    return app


async def _not_ready(batcher: Batcher, timeout_s: float) -> str | None:
    if not batcher.alive:
        return "the batcher has stopped"
    if batcher.closing:
        return "shutting down"
    probe = asyncio.get_running_loop().run_in_executor(batcher.executor, lambda: None)
    try:
        await asyncio.wait_for(probe, timeout_s)
    except TimeoutError:
        return f"the model thread did not answer within {timeout_s:g} s"
    return None


def _error_text(exc: BaseException) -> tuple[str, int]:
    """What a client is told of ``exc``, and the websocket close code: the request's problem,
    never the server's internals (a traceback, a path, a device's state)."""
    if isinstance(exc, ValueError):
        return f"{type(exc).__name__}: {exc}", 1003
    if isinstance(exc, Unavailable):
        return f"Unavailable: {exc}", 1013
    if isinstance(exc, TimeoutError):
        return f"TimeoutError: {exc}", 1011
    if isinstance(exc, NonFiniteAction):  # the model's failure, not the request's: no traceback
        log.error("a step was refused: %s", exc)
        return f"NonFiniteAction: {exc}", 1011
    log.error("a request failed", exc_info=exc)
    return f"internal error ({type(exc).__name__}); see the server's log", 1011


HTTP_STATUS = [  # the first that matches; ValueError after its subclass BodyTooLarge
    (BodyTooLarge, 413),
    (ValueError, 400),
    (UnknownSession, 404),
    (EvictedSession, 410),
    (Unavailable, 503),
    (TimeoutError, 504),
]


def _http_error(exc: Exception, close: bool = False) -> Response:
    """The answer to a failed request; ``close``: close the connection with it (a body left
    unread, which uvicorn would otherwise read to its end, however long)."""
    if isinstance(exc, ClientGone):
        return Response(status_code=499)  # nginx's "client closed request"; nobody reads it
    status = next((code for kind, code in HTTP_STATUS if isinstance(exc, kind)), 500)
    headers = {"connection": "close"} if close else None
    if isinstance(exc, (UnknownSession, EvictedSession)):
        reply = {"error": str(exc), "evicted": isinstance(exc, EvictedSession)}
        return JSONResponse(reply, status_code=status, headers=headers)
    return JSONResponse({"error": _error_text(exc)[0]}, status_code=status, headers=headers)


async def _websocket_reply(message: dict, policy, stream, batcher: Batcher, admission) -> bytes:
    """The reply to one websocket message; raises for a bad request or a failed step."""
    data = message.get("bytes")
    if data is None:
        raise wire.WireError("expected a binary msgpack message, got text")
    max_bytes = admission.config.max_message_bytes
    _, observation = await admission(
        lambda d: wire.unpack(d, max_bytes), data, stream.adapter.websocket_observation
    )
    return wire.pack(await stream.answer(policy, observation, batcher))


async def _websocket_episode(
    ws: WebSocket, policy, stream, batcher: Batcher, admission, config, closing: asyncio.Event
):
    """Answer one websocket connection's messages until it closes, falls silent for
    ``ws_idle_s``, sends something wrong or the server drains (``closing``: 1013 once no
    request is in flight). While a step runs the next message is already awaited, so that a
    hang-up cancels the step (the session is gone with the connection)."""
    received: asyncio.Task | None = None
    draining = asyncio.ensure_future(closing.wait())
    try:
        while True:
            if received is None:
                received = asyncio.ensure_future(ws.receive())
            await asyncio.wait(
                {received, draining}, timeout=config.ws_idle_s, return_when=asyncio.FIRST_COMPLETED
            )
            if not received.done():  # a message that came as the drain began is answered first
                if draining.done():
                    await _close(ws, "the policy server is shutting down; retry later", 1013)
                else:
                    await _close(ws, f"idle for {config.ws_idle_s:g} s", 1001)
                return
            if received.exception() is not None:  # the connection broke: nothing to answer
                return
            message, received = received.result(), None
            if message["type"] == "websocket.disconnect":
                return
            work = asyncio.ensure_future(
                _websocket_reply(message, policy, stream, batcher, admission)
            )
            received = asyncio.ensure_future(ws.receive())
            await asyncio.wait({work, received}, return_when=asyncio.FIRST_COMPLETED)
            if not work.done() and _hung_up(received):
                work.cancel()
                return
            try:
                await ws.send_bytes(await work)
            except Exception as exc:  # noqa: BLE001 - errors go to this client; others carry on
                await _close(ws, *_error_text(exc))
                return
    except WebSocketDisconnect:
        return
    finally:
        draining.cancel()
        if received is not None:
            received.cancel()


def _hung_up(received: asyncio.Task) -> bool:
    """Whether a finished receive says the client has gone (a pipelined message: not)."""
    if not received.done():
        return False
    return received.exception() is not None or received.result()["type"] == "websocket.disconnect"


async def _close(ws: WebSocket, text: str, code: int) -> None:
    try:
        await ws.send_text(text)
        await ws.close(code=code)
    except Exception:  # noqa: BLE001 - the client may be gone already
        pass


async def _unless_client_leaves(request: Request, work):
    """Await ``work``; cancel it and raise ClientGone if the client hangs up first."""
    task = asyncio.ensure_future(work)

    async def hang_up():
        while (await request.receive())["type"] != "http.disconnect":
            pass

    gone = asyncio.ensure_future(hang_up())
    try:
        await asyncio.wait({task, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        gone.cancel()
    if not task.done():
        task.cancel()
        raise ClientGone
    return task.result()


async def _act(observation: dict, session, stream, batcher: Batcher) -> dict:
    """One POST /act: reset, observe or step the session (a one-off episode without one)."""
    policy = session.policy if session is not None else FourDVLAPolicy(batcher.model)
    async with session.lock if session is not None else contextlib.nullcontext():
        return await stream.answer(policy, observation, batcher, anonymous=session is None)


def lower_priority(increment: int) -> None:
    """Lower the calling thread's scheduling priority by ``increment`` nice levels (Linux
    schedules each thread on its own; the threads it starts inherit the value). Elsewhere, or
    where the system refuses, the priority stays as it was."""
    if increment <= 0 or not hasattr(os, "setpriority"):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
    except OSError as exc:
        log.warning("transport_nice: the priority was left as it was (%s)", exc)


def serve(
    load_model: Callable[[], object],
    config: ServeConfig,
    make_adapter: Callable[[object], Adapter] | None = None,
    recorder: Recorder | None = None,
    about: dict | None = None,
) -> None:
    """Load the model with ``load_model()`` and serve it until SIGTERM (drained: the requests
    in progress are answered within ``shutdown_grace_s``, new ones refused) or Ctrl-C (at once).
    ``make_adapter(model)`` gives the protocol (``create_app``'s ``adapter``).

    The main thread loads the model and then runs every forward pass and history encode
    (``MainThreadExecutor``); the HTTP / websocket server runs its event loop on a second thread.
    """
    import uvicorn  # the serve extra; only running a server needs it

    model = load_model()
    adapter = make_adapter(model) if make_adapter is not None else None
    executor = MainThreadExecutor()
    app = create_app(model, config, executor, adapter, recorder, about)
    batcher, requests = app.state.batcher, app.state.requests
    server = uvicorn.Server(uvicorn_config(app, config, requests, timeout_graceful_shutdown=2))

    def run_transport():
        lower_priority(config.transport_nice)  # inherited by the threads the loop starts
        server.run()

    http = threading.Thread(target=run_transport, name="fourdvla-http", daemon=True)

    async def drain_and_exit():
        await drain(batcher, requests, config.shutdown_grace_s)
        server.should_exit = True

    def stop(*_):
        loop = getattr(app.state, "loop", None)
        if loop is None or batcher.closing:  # not started yet, or a second SIGTERM: now
            server.should_exit = True
        else:

            def start_draining():
                # Held: the loop keeps only a weak reference to a task.
                app.state.drain = loop.create_task(drain_and_exit())

            loop.call_soon_threadsafe(start_draining)

    signal.signal(signal.SIGTERM, stop)
    http.start()
    try:
        executor.run_until(lambda: not http.is_alive())
    except KeyboardInterrupt:
        pass
    finally:
        server.should_exit = True
        http.join(timeout=config.shutdown_grace_s + 5)
        if recorder is not None:  # Ctrl-C skips the application's shutdown
            recorder.close()
