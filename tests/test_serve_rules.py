"""The policy server's last gaps, probed on loopback against the real server: a refused body is
never read, a shutdown answers or refuses every request in progress, observes and anonymous
requests keep the steps' queue rules, and malformed requests are bad requests, not failures."""

import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import json_numpy
import msgpack
import numpy as np
import pytest
from helpers import small_model
from served import Gate, Served, actions, free_port

from fourdvla.client import PolicyClient
from fourdvla.policy import FourDVLAPolicy
from fourdvla.serve import wire

BODY_LIMIT = 64 << 20  # what a refused client tries to stream after its refusal


@pytest.fixture(scope="module")
def model():
    return small_model(views=("agentview",), window=5, num_frames=3)


@pytest.fixture(scope="module")
def stream(episode):
    return [
        {"instruction": o["instruction"], "cameras": {"agentview": o["cameras"]["agentview"]}}
        for o in episode[:6]
    ]


@pytest.fixture(scope="module")
def expected(model, stream):
    policy = FourDVLAPolicy(model)
    return [policy.step(o) for o in stream]


# A refused body.


def _head(extra: str, length: int | None = 1 << 30) -> bytes:
    framing = "Transfer-Encoding: chunked" if length is None else f"Content-Length: {length}"
    return f"POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\n{framing}\r\n{extra}\r\n".encode()


def _streamed_after(sock: socket.socket, chunk: bytes) -> int:
    """Bytes of ``chunk`` sent over and over until the server closes, at most BODY_LIMIT."""
    sent = 0
    try:
        while sent < BODY_LIMIT:
            sock.sendall(chunk)
            sent += len(chunk)
    except OSError:  # broken pipe or reset: the server closed the connection
        pass
    return sent


@pytest.mark.parametrize(
    ("refusal", "head", "status"),
    [
        ("no API key", _head(""), b"401"),
        ("foreign Origin", _head("Origin: http://evil.example\r\n"), b"403"),
        ("declared over the limit", _head(""), b"413"),
    ],
)
def test_a_refused_body_is_never_read(model, refusal, head, status):
    key = "s3cret" if refusal == "no API key" else None
    with (
        Served(model, api_key=key, max_message_bytes=1 << 20) as served,
        socket.create_connection(("127.0.0.1", served.config.port)) as sock,
    ):
        sock.settimeout(10)
        sock.sendall(head)
        assert sock.recv(4096).startswith(b"HTTP/1.1 " + status)
        assert _streamed_after(sock, b" " * (1 << 16)) < BODY_LIMIT  # closed, not drained
        assert httpx.get(served.url + "/healthz").text == "OK"


def test_a_chunked_body_over_the_limit_is_not_read_to_its_end(model):
    with (
        Served(model, max_message_bytes=1 << 20) as served,
        socket.create_connection(("127.0.0.1", served.config.port)) as sock,
    ):
        sock.settimeout(10)
        sock.sendall(_head("", length=None))
        chunk = b"%x\r\n" % (64 << 10) + b" " * (64 << 10) + b"\r\n"
        assert _streamed_after(sock, chunk) < BODY_LIMIT


# Shutdown.


def _http_answer(sock: socket.socket) -> bytes:
    answer = b""
    while not answer.endswith(b"}"):  # a JSON body, sent whole
        data = sock.recv(4096)
        if not data:
            break
        answer += data
    return answer


def _closed(ws) -> tuple[str | bytes | None, int]:
    """What a websocket receives before its close (None: nothing) and the close code."""
    from websockets.exceptions import ConnectionClosed

    last = None
    try:
        while True:
            last = ws.recv(timeout=60)
    except ConnectionClosed as closed:
        return last, closed.rcvd.code


def test_sigterm_answers_or_refuses_every_request_in_progress(model, stream, tmp_path):
    """An upload still arriving after uvicorn's own 2 s, a websocket step sent with the signal,
    idle websockets: each is answered, or refused with the reason and 1013 / 503."""
    from websockets.sync.client import connect

    model.save_pretrained(tmp_path / "ckpt")
    port = free_port()
    command = [sys.executable, "-m", "fourdvla.cli", "serve", str(tmp_path / "ckpt")]
    process = subprocess.Popen(
        [*command, "--port", str(port), "--shutdown-grace-s", "60"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with PolicyClient(port=port, retries=60, retry_wait=0.5, timeout=60) as robot:
            robot.infer(stream[0])  # loaded and answering
        body = json_numpy.dumps(stream[1]).encode()
        uri = f"ws://127.0.0.1:{port}"
        with (
            socket.create_connection(("127.0.0.1", port)) as upload,
            connect(uri) as idle,
            connect(uri) as stepping,
        ):
            upload.sendall(_head("Content-Type: application/json\r\n", len(body)))
            upload.sendall(body[: len(body) // 2])
            for ws in (idle, stepping):
                ws.recv()  # the metadata
            stepping.send(wire.pack(stream[1]))
            process.send_signal(signal.SIGTERM)
            time.sleep(3)  # past uvicorn's graceful timeout, which the drain must not leave to
            upload.sendall(body[len(body) // 2 :])
            upload.settimeout(60)
            answer = _http_answer(upload)
            assert answer.startswith(b"HTTP/1.1 503") and b"shutting down" in answer, answer
            reply = stepping.recv(timeout=60)
            if isinstance(reply, bytes):  # in the batcher before the signal: answered
                assert wire.unpack(reply)["actions"].shape == (7,)
            else:
                assert "shutting down" in reply
            for ws in (stepping, idle):
                last, code = _closed(ws)
                assert code == 1013 and "shutting down" in (last or reply), (last, code)
        assert process.wait(timeout=60) == 0, process.stderr.read()[-2000:]
    finally:
        if process.poll() is None:
            process.kill()


# Observes and anonymous requests.


@pytest.fixture()
def gate():
    """A Gate that is open again when the test ends, pass or fail, so no thread waits on."""
    gate = Gate()
    yield gate
    gate.open()


def test_an_observe_has_a_deadline(model, stream, expected, gate):
    with Served(model, gate.executor, request_timeout_s=0.5) as served:
        session = served.session()
        gate.close()
        late = served.act(stream[0], session_id=session, observe=True, timeout=10)
        assert late.status_code == 504, late.text
        gate.open()
        # The abandoned observe left no frame: the session's first step is its episode's first.
        np.testing.assert_allclose(
            actions(served.act(stream[0], session_id=session)), expected[0], atol=1e-5
        )


def test_a_retried_observe_adds_its_frame_once(model, stream, gate):
    reference = FourDVLAPolicy(model)
    reference.step(stream[0])
    reference.observe(stream[1])
    with Served(model, gate.executor) as served:
        session = served.session()
        actions(served.act(stream[0], session_id=session))
        gate.close()
        with pytest.raises(httpx.ReadTimeout):  # the client hangs up, then retries
            served.act(stream[1], session_id=session, observe=True, timeout=0.5)
        time.sleep(0.3)
        gate.open()
        assert served.act(stream[1], session_id=session, observe=True).status_code == 200
        # One copy of the frame in the history, as in process.
        step = served.act(stream[2], session_id=session)
        np.testing.assert_allclose(actions(step), reference.step(stream[2]), atol=1e-5)


def test_anonymous_requests_never_share_a_sessions_batch(model, stream, expected, gate):
    with Served(model, gate.executor, max_batch=8, max_wait_ms=0) as served:
        robot = served.session()
        gate.close()
        with ThreadPoolExecutor(5) as pool:
            anonymous = [pool.submit(served.act, stream[0]) for _ in range(4)]
            time.sleep(1.0)  # one holds the model, three wait
            mine = pool.submit(served.act, stream[0], session_id=robot)
            time.sleep(0.5)
            gate.open()
            reply = mine.result()
            others = [f.result() for f in anonymous]
        np.testing.assert_allclose(actions(reply), expected[0], atol=1e-5)
        assert json_numpy.loads(reply.content)["server_timing"]["batch_size"] == 1
        for other in others:
            assert json_numpy.loads(other.content)["server_timing"]["batch_size"] == 1


def test_anonymous_observes_keep_the_queue_rules(model, stream, gate):
    with Served(model, gate.executor, max_queue=4, max_batch=1, max_wait_ms=0) as served:
        gate.close()
        with ThreadPoolExecutor(6) as pool:
            observes = [pool.submit(served.act, stream[0], observe=True) for _ in range(6)]
            time.sleep(1.0)  # one holds the model, two wait (half the queue): the rest refused
            gate.open()
            replies = [f.result() for f in observes]
        refused = [r for r in replies if r.status_code != 200]
        assert len(refused) >= 3, [r.text for r in replies]
        assert all(r.status_code == 503 and "without a session" in r.text for r in refused)


# Bad requests.


def _ws_refusal(served, message: bytes) -> tuple[str, int]:
    from websockets.sync.client import connect

    with connect(served.uri) as ws:
        ws.recv()
        ws.send(message)
        return _closed(ws)


def test_malformed_requests_are_bad_requests_with_a_reason(model, stream, caplog):
    camera = stream[0]["cameras"]["agentview"]
    named = {"instruction": "pick", "cameras": {1: camera, "wrist": camera}}
    with Served(model) as served, caplog.at_level("ERROR", logger="fourdvla.serve.server"):
        for message, reason in (
            (msgpack.packb(None), "message: must be a map"),
            (msgpack.packb(3), "message: must be a map"),
            (wire.pack(named), "cameras: names must be strings, got 1"),
        ):
            text, code = _ws_refusal(served, message)
            assert code == 1003 and reason in text, (text, code)
        for body, reason in (
            (b"null", "message: must be a map"),
            (json_numpy.dumps(dict(stream[0], instruction="pick \ud800 up")), "not valid Unicode"),
        ):
            reply = httpx.post(served.url + "/act", content=body)
            assert reply.status_code == 400 and reason in reply.json()["error"], reply.text
        assert "a request failed" not in caplog.text  # no traceback: nothing failed
        assert served.act(stream[0]).status_code == 200


def test_the_drain_closes_an_idle_websocket_with_1013(model):
    """In process: the drain's own part (the signal handler only starts it)."""
    import asyncio

    from websockets.sync.client import connect

    from fourdvla.serve.drain import drain

    with Served(model) as served, connect(served.uri) as ws:
        ws.recv()
        app = served.app
        done = threading.Event()
        coroutine = drain(app.state.batcher, app.state.requests, 30)
        future = asyncio.run_coroutine_threadsafe(coroutine, app.state.loop)
        future.add_done_callback(lambda _: done.set())
        text, code = _closed(ws)
        assert code == 1013 and "shutting down" in text
        assert done.wait(30) and app.state.requests.count == 0
