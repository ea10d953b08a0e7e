"""The policy server against real peers: openpi-client from PyPI, this project's client, HTTP."""

import asyncio
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import json_numpy
import numpy as np
import pytest
from helpers import small_model
from hypothesis import given, settings
from hypothesis import strategies as st
from served import Served, free_port

from fourdvla.client import PolicyClient
from fourdvla.model import FourDVLA
from fourdvla.policy import FourDVLAPolicy
from fourdvla.serve import wire
from fourdvla.serve.server import Batcher, ServeConfig


def open_session(url: str, **headers) -> str:
    reply = httpx.post(url + "/sessions", headers=headers)
    assert reply.status_code == 200, reply.text
    return reply.json()["session_id"]


@pytest.fixture(scope="module")
def model():
    return small_model(views=("agentview",), window=5, num_frames=3)


@pytest.fixture(scope="module")
def server(model):
    running = Served(model, max_message_bytes=4 << 20, max_image_side=512, max_wait_ms=20)
    yield running
    running.close()


@pytest.fixture(scope="module")
def stream(episode):
    """Observations with one camera, as the model wants."""
    return [
        {"instruction": o["instruction"], "cameras": {"agentview": o["cameras"]["agentview"]}}
        for o in episode[:6]
    ]


def test_openpi_client_is_a_peer(server, stream):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(host="127.0.0.1", port=server.config.port)
    meta = client.get_server_metadata()
    assert meta["server"] == "fourdvla" and meta["views"] == ["agentview"]
    first = client.infer(stream[0])["actions"]
    for obs in stream[1:3]:
        reply = client.infer(obs)
        assert reply["actions"].shape == (7,) and np.isfinite(reply["actions"]).all()
        assert reply["server_timing"]["infer_ms"] > 0
    # openpi-client's reset() sends nothing; a new episode on its connection is this message.
    client.reset()
    assert not np.allclose(client.infer(stream[0])["actions"], first, atol=1e-5)
    assert client.infer({"reset": True}) == {"reset": True}
    np.testing.assert_allclose(client.infer(stream[0])["actions"], first, atol=1e-5)


def test_sessions_are_isolated(model, server, stream):
    reference = FourDVLAPolicy(model)
    expected = [reference.step(obs) for obs in stream]

    other = [dict(o, instruction="open the top drawer") for o in reversed(stream)]
    got = {}

    def run(name, observations):
        with PolicyClient(port=server.config.port) as client:
            got[name] = [client.infer(o)["actions"] for o in observations]

    threads = [
        threading.Thread(target=run, args=("a", stream)),
        threading.Thread(target=run, args=("b", other)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, e in zip(got["a"], expected, strict=True):
        np.testing.assert_allclose(a[:6], e[:6], atol=1e-4)
        assert a[6] == e[6]
    # Reset starts a new episode on the same connection.
    with PolicyClient(port=server.config.port) as client:
        first = client.infer(stream[0])["actions"]
        client.infer(stream[1])
        client.reset()
        np.testing.assert_allclose(client.infer(stream[0])["actions"], first, atol=1e-5)


def test_observed_frames_join_the_history(model, server, stream):
    """Chunk execution: the frames between predictions are observed, as the in-process policy
    does, and give the same actions; without them the history differs."""
    reference = FourDVLAPolicy(model)
    expected = []
    for i, obs in enumerate(stream):
        if i % 3 == 0:
            expected.append(reference.step(obs))
        else:
            reference.observe(obs)
    with PolicyClient(port=server.config.port) as client:
        got = []
        for i, obs in enumerate(stream):
            if i % 3 == 0:
                got.append(client.infer(obs)["actions"])
            else:
                assert client.observe(obs)["observed"] is True
    for a, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(a, e, atol=1e-5)
    skipped = FourDVLAPolicy(model)
    without = [skipped.step(obs) for obs in stream[::3]]
    assert any(np.abs(w - e).max() > 1e-4 for w, e in zip(without, expected, strict=True))
    http = httpx.post(
        f"{server.url}/act",
        content=json_numpy.dumps(
            {**stream[0], "session_id": open_session(server.url), "observe": True}
        ),
        timeout=60,
    )
    assert http.status_code == 200 and json_numpy.loads(http.content)["observed"] is True


def test_concurrent_steps_are_batched(server, stream):
    server.app.state.batcher.batch_sizes.clear()
    barrier = threading.Barrier(4)

    def run():
        with PolicyClient(port=server.config.port) as client:
            for obs in stream[:3]:
                barrier.wait()
                client.infer(obs)

    threads = [threading.Thread(target=run) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert max(server.app.state.batcher.batch_sizes) > 1


def test_bad_messages_get_errors_while_others_carry_on(server, stream):
    from websockets.sync.client import connect

    good = PolicyClient(port=server.config.port)
    good.infer(stream[0])
    uri = f"ws://127.0.0.1:{server.config.port}"
    bad_inputs = [
        b"\xc1\xc1 not msgpack",
        wire.pack(
            {
                "instruction": "x",
                "cameras": {
                    "agentview": {
                        "rgb": {"__ndarray__": True, "data": b"\0" * 8, "dtype": "|O", "shape": [1]}
                    }
                },
            }
        ),
        wire.pack(
            {
                "instruction": "pick",
                "cameras": {
                    "agentview": {
                        k: v for k, v in stream[0]["cameras"]["agentview"].items() if k != "K"
                    }
                },
            }
        ),
        wire.pack(
            {
                "instruction": "pick",
                "cameras": {
                    "agentview": {
                        **stream[0]["cameras"]["agentview"],
                        "rgb": np.zeros((600, 20, 3), np.uint8),
                        "depth": np.zeros((600, 20), np.float32),
                    }
                },
            }
        ),
    ]
    expected = [
        "malformed message",
        "refused dtype '|O'",
        "cameras['agentview']['K']: missing",
        "over the server's limit of 512",
    ]
    for data, message in zip(bad_inputs, expected, strict=True):
        with connect(uri) as ws:
            ws.recv()  # metadata
            ws.send(data)
            reply = ws.recv()
            assert isinstance(reply, str) and message in reply, reply
    with connect(uri, max_size=None) as ws:  # over the message size limit
        ws.recv()
        ws.send(b"\0" * (5 << 20))
        with pytest.raises(Exception):  # noqa: B017 - the server closes with 1009
            ws.recv()
    good.infer(stream[1])  # the other session never noticed
    good.close()
    assert httpx.get(server.url + "/healthz").text == "OK"


def test_http_act_with_sessions(server, stream, model):
    def act(obs, **extra):
        body = json_numpy.dumps({**obs, **extra})
        reply = httpx.post(server.url + "/act", content=body, timeout=60)
        assert reply.status_code == 200, reply.text
        return json_numpy.loads(reply.text)["actions"]

    reference = FourDVLAPolicy(model)
    expected = [reference.step(o) for o in stream[:3]]
    r1, r2 = open_session(server.url), open_session(server.url)
    for i, obs in enumerate(stream[:3]):
        np.testing.assert_allclose(act(obs, session_id=r1)[:6], expected[i][:6], atol=1e-4)
    # OpenVLA's flat form for a one-view model; a fresh session id starts a new episode.
    cam = stream[0]["cameras"]["agentview"]
    flat = {
        "image": cam["rgb"],
        "depth": cam["depth"],
        "K": cam["K"],
        "cam_to_base": cam["cam_to_base"],
        "instruction": stream[0]["instruction"],
    }
    np.testing.assert_allclose(act(flat, session_id=r2)[:6], expected[0][:6], atol=1e-4)
    np.testing.assert_allclose(
        act(stream[0], session_id=r1, reset=True)[:6], expected[0][:6], atol=1e-4
    )
    bad = httpx.post(server.url + "/act", content=json_numpy.dumps({"instruction": "x"}))
    assert bad.status_code == 400 and "needs 'cameras'" in bad.json()["error"]
    # A reset on its own, as on the websocket, then the episode starts again.
    act(stream[1], session_id=r1)
    reset = httpx.post(server.url + "/act", json={"session_id": r1, "reset": True}, timeout=60)
    assert reset.status_code == 200 and reset.json() == {"reset": True}
    np.testing.assert_allclose(act(stream[0], session_id=r1)[:6], expected[0][:6], atol=1e-4)


def test_http_malformed_arrays_are_bad_requests(server, stream):
    cam = stream[0]["cameras"]["agentview"]
    for array, message in [
        ({"__numpy__": "AAAA", "dtype": ",", "shape": [1]}, "unknown dtype ','"),
        ({"__numpy__": "AAAAAAAAAAA=", "dtype": "|O", "shape": [1]}, "refused dtype '|O'"),
        ({"__numpy__": "AAAA", "dtype": "|u1"}, "bad array shape None"),
        ({"__numpy__": "AAAA", "dtype": "<f4", "shape": [2]}, "array data has 3 bytes"),
        ({"__numpy__": "not base64!", "dtype": "|u1", "shape": [1]}, "base64"),
    ]:
        body = json_numpy.dumps(
            {"instruction": "x", "cameras": {"agentview": {**cam, "rgb": array}}}
        )
        reply = httpx.post(server.url + "/act", content=body, timeout=60)
        assert reply.status_code == 400 and message in reply.json()["error"], reply.text


def test_model_failures_are_answered_and_the_server_carries_on(model, stream, monkeypatch):
    """A history encode, a ``finish`` or a whole batch that raises once (a GPU out of memory, say)
    is an error for the requests it hit at most; the batcher serves every later request."""
    reference = FourDVLAPolicy(model)
    expected = [reference.step(obs) for obs in stream]
    running = Served(model, max_batch=2, max_wait_ms=300)
    faults = {"encode": 0, "finish": 0, "batch": 0}

    def once(name, real, when=lambda *args: True):
        def call(*args):
            if faults[name] and when(*args):
                faults[name] -= 1
                raise RuntimeError(f"injected {name} failure")
            return real(*args)

        return call

    def history(_, pixels):  # the history encodes only, not the forward's current views
        return tuple(pixels.shape[-2:]) == model.config.history_size

    monkeypatch.setattr(FourDVLA, "encode_images", once("encode", FourDVLA.encode_images, history))
    monkeypatch.setattr(FourDVLAPolicy, "finish", once("finish", FourDVLAPolicy.finish))
    batcher = running.app.state.batcher
    monkeypatch.setattr(batcher, "_forward", once("batch", batcher._forward))

    def act(obs, session):
        body = json_numpy.dumps({**obs, "session_id": sessions[session]})
        return httpx.post(running.url + "/act", content=body, timeout=30)

    try:
        sessions = {name: open_session(running.url) for name in "hg"}
        a = PolicyClient(port=running.config.port, timeout=30)
        # The encode after the first reply fails: the frame stays pending, the next step
        # encodes it, and the actions are the in-process ones (no history was lost).
        faults["encode"] = 1
        for obs, action in zip(stream[:3], expected[:3], strict=True):
            np.testing.assert_allclose(a.infer(obs)["actions"], action, atol=1e-5)
        assert faults["encode"] == 0
        # finish fails for one of two requests batched together: a 500 for that one only, and
        # both sessions carry on.
        faults["finish"] = 1
        with ThreadPoolExecutor(2) as pool:
            ok, failed = sorted(pool.map(act, stream[:2], "hg"), key=lambda r: r.status_code)
        assert (ok.status_code, failed.status_code) == (200, 500), failed.text
        # The reply names the kind of failure, not its internals (those go to the log).
        assert "internal error (RuntimeError)" in failed.text
        assert "injected" not in failed.text
        assert json_numpy.loads(ok.text)["server_timing"]["batch_size"] == 2
        assert act(stream[1], "h").status_code == act(stream[1], "g").status_code == 200
        np.testing.assert_allclose(a.infer(stream[3])["actions"], expected[3], atol=1e-5)
        # A whole batch fails: its request gets the error, later ones are served.
        faults["batch"] = 1
        with pytest.raises(RuntimeError, match=r"internal error \(RuntimeError\)"):
            a.infer(stream[4])
        with PolicyClient(port=running.config.port, timeout=30) as b:
            np.testing.assert_allclose(b.infer(stream[0])["actions"], expected[0], atol=1e-5)
        assert act(stream[2], "h").status_code == 200
        assert httpx.get(running.url + "/healthz").text == "OK"
    finally:
        running.close()


def test_healthz_reports_a_stopped_batcher(model, stream):
    running = Served(model)
    try:
        client = PolicyClient(port=running.config.port, timeout=30)
        client.infer(stream[0])
        task = running.app.state.batcher.task
        task.get_loop().call_soon_threadsafe(task.cancel)
        deadline = time.time() + 10
        while not task.done():
            assert time.time() < deadline
            time.sleep(0.02)
        health = httpx.get(running.url + "/healthz")
        assert health.status_code == 503 and "batcher has stopped" in health.text
        with pytest.raises(RuntimeError, match="batcher has stopped"):
            client.infer(stream[1])  # an error, not a robot waiting forever
    finally:
        running.close()


def test_client_gives_up_on_a_silent_server(stream):
    """A server that never answers: the client raises after its timeout and closes."""
    from websockets.sync.server import serve

    def silent(ws):
        ws.send(wire.pack({"server": "silent"}))
        for _ in ws:  # reads every request, answers none
            pass

    with serve(silent, "127.0.0.1", 0) as peer:
        threading.Thread(target=peer.serve_forever, daemon=True).start()
        client = PolicyClient(port=peer.socket.getsockname()[1], timeout=0.3)
        tick = time.perf_counter()
        with pytest.raises(TimeoutError, match=r"no reply within 0\.3 s"):
            client.infer(stream[0])
        assert time.perf_counter() - tick < 5
        with pytest.raises(Exception):  # noqa: B017 - closed: a late reply is never misread
            client.infer(stream[0])
        peer.shutdown()


def test_batch_sizes_are_bounded(model, stream):
    """A long-running server keeps only the last ``keep_sizes`` batch sizes."""
    batcher = Batcher(model, max_batch=1, max_wait_ms=0, keep_sizes=3)
    policy = FourDVLAPolicy(model)

    async def run():
        for obs in stream[:5]:
            await batcher.step(policy, obs)

    asyncio.run(run())
    batcher.executor.shutdown()
    assert list(batcher.batch_sizes) == [1, 1, 1]


def test_api_keys(model, stream):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    with pytest.raises(ValueError, match="API key"):
        ServeConfig(host="0.0.0.0")
    secured = Served(model, api_key="s3cret")
    try:
        with pytest.raises(Exception):  # noqa: B017 - the handshake is refused (403)
            WebsocketClientPolicy(host="127.0.0.1", port=secured.config.port)
        with pytest.raises(ConnectionRefusedError):
            PolicyClient(port=secured.config.port, api_key="wrong", retries=1)
        with PolicyClient(port=secured.config.port, api_key="s3cret") as client:
            assert client.infer(stream[0])["actions"].shape == (7,)
        keyed = WebsocketClientPolicy(host="127.0.0.1", port=secured.config.port, api_key="s3cret")
        assert keyed.infer(stream[0])["actions"].shape == (7,)
        body = json_numpy.dumps(stream[0])
        assert httpx.post(secured.url + "/act", content=body).status_code == 401
        ok = httpx.post(
            secured.url + "/act",
            content=body,
            timeout=60,
            headers={"Authorization": "Api-Key s3cret"},
        )
        assert ok.status_code == 200
    finally:
        secured.close()


arrays = st.builds(
    lambda dtype, shape, seed: np.random.default_rng(seed).integers(0, 100, shape).astype(dtype),
    st.sampled_from(["uint8", "int16", "int64", "float32", "float64", "bool"]),
    st.lists(st.integers(0, 4), max_size=3).map(tuple),
    st.integers(0, 1000),
)


@settings(max_examples=100, deadline=None)
@given(arrays)
def test_wire_round_trip(array):
    back = wire.unpack(wire.pack({"a": array, "n": [1, "x", array]}))
    np.testing.assert_array_equal(back["a"], array)
    assert back["a"].dtype == array.dtype and back["n"][1] == "x"


def test_wire_refuses_a_dtype_numpy_parses_as_code():
    """np.dtype(",") raises SyntaxError, not TypeError: still a WireError."""
    import msgpack

    data = msgpack.packb({"__ndarray__": True, "data": b"", "dtype": ",", "shape": [0]})
    with pytest.raises(wire.WireError, match="unknown dtype ','"):
        wire.unpack(data)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_decoder_never_crashes_on_bytes(data):
    try:
        wire.unpack(data)
    except wire.WireError:
        pass


leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=10),
    st.binary(max_size=20),
)
fake_array = st.fixed_dictionaries(
    {
        "__ndarray__": st.just(True),
        "data": st.binary(max_size=64),
        "dtype": st.one_of(
            st.sampled_from(
                ["<f4", "|u1", "|O", "V8", "<c8", "S3", "<M8[s]", "[('a','<i4')]", "(2,)f4", ","]
            ),
            st.text(max_size=8),
        ),
        "shape": st.lists(st.integers(-3, 70), max_size=4),
    }
)
messages = st.recursive(
    st.one_of(leaf, fake_array),
    lambda children: st.one_of(
        st.lists(children, max_size=4), st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=400, deadline=None)
@given(messages)
def test_decoder_never_crashes_on_structured_input(message):
    import msgpack

    data = msgpack.packb(message, use_bin_type=True)
    try:
        decoded = wire.unpack(data)
    except wire.WireError:
        return
    # Whatever decodes is plain data or safe numeric arrays.
    stack = [decoded]
    while stack:
        item = stack.pop()
        if isinstance(item, np.ndarray):
            assert item.dtype.kind in "biuf"
        elif isinstance(item, dict):
            stack += list(item.values())
        elif isinstance(item, list):
            stack += item


def test_client_imports_without_torch():
    """The robot side installs the client without torch: importing it must not load torch."""
    code = (
        "import sys, fourdvla.client; "
        "heavy = [m for m in ('torch', 'transformers') if m in sys.modules]; "
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_serve_command_answers_and_stops_on_sigterm(model, stream, tmp_path):
    """``fourdvla serve``: the model on the main thread, the server on another; SIGTERM ends it."""
    import signal

    model.save_pretrained(tmp_path / "ckpt")
    port = free_port()
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fourdvla.cli",
            "serve",
            str(tmp_path / "ckpt"),
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        client = PolicyClient(port=port, retries=60, retry_wait=0.5)
        local = FourDVLAPolicy(model)
        for observation in stream[:3]:
            reply = client.infer(observation)
            np.testing.assert_allclose(reply["actions"], local.step(observation), atol=1e-5)
        client.close()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0, process.stderr.read()[-2000:]
    finally:
        if process.poll() is None:
            process.kill()
