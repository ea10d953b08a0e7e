"""Policy server under attack, with a victim robot stepping throughout: does one client hurt
another, or get anything but a refusal? Structure-aware fuzzing of both protocols (hypothesis)
plus every attack the hardening tests make, on loopback, bounded in count and time.

Phases, the victim (one ``PolicyClient``, its own episode) stepping in all of them:

1. quiet: the victim alone (``--quiet-seconds``), its p99 step latency the reference;
2. attack (``--seconds``): hostile input from several threads at once: hypothesis-built msgpack
   observations and json-numpy bodies (wrong dtypes, shapes, keys, nesting, instructions with
   special tokens), message and JSON bombs, long instructions, chunked and oversize bodies,
   bodies streamed after their refusal (403, 413), forged and huge session ids, session floods,
   foreign Origins and Hosts, slow headers, silent sockets, connection floods up to the cap,
   messages that are not maps, camera names that are not strings, lone-surrogate instructions,
   anonymous observes and a session's observes hanging up at once, clients hanging up
   mid-step, and, at 1 Hz (valid steps take the model's time, which on a loaded 2-core machine
   is most of a second), another robot stepping with ``<IMG_CONTEXT>`` in its instruction and a
   session sending geometry that overflows float32 (depth 3e38, translations 3e38 and 1e300,
   fx = fy = 1e-300) between valid steps;
3. flood (``--flood-seconds``): bursts of valid steps from many clients past the queue limit,
   apart, because valid work takes the model's time (backpressure refuses the excess, it
   cannot make the admitted steps free);
4. shutdown: SIGTERM with websocket steps sent with it, idle websockets and an upload still
   arriving after uvicorn's own 2 s.

Reported: requests tried per attack, server crashes (the process died or ``/healthz`` failed),
victim errors (a NaN action is one), the victim's p99 under attack against its quiet p99, the
server's peak RSS (VmHWM), what hostile input got back (refused, a server failure: 1011 / 500,
actions, NaN actions), the body bytes the server took after a refusal, and how each request in
progress at SIGTERM ended (answered, refused 1013 / 503, dropped). The server is ``fourdvla
serve`` (its defaults) in its own process, the tiny model.

    python benchmarks/serve_fuzz.py --out benchmarks/results/serve_fuzz.json
    python benchmarks/serve_fuzz.py --server-cpus 0 --harness-cpus 1   # attackers off its CPU
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path

import harness
import httpx
import json_numpy
import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Attack:
    """Shared state of the attackers: the deadline and what each one tried."""

    def __init__(self, port: int, seconds: float):
        self.port, self.url = port, f"http://127.0.0.1:{port}"
        self.ws = f"ws://127.0.0.1:{port}"
        self.deadline = time.monotonic() + seconds
        self.tried: Counter = Counter()
        self.lock = threading.Lock()
        # What hostile input got back: refused (1003 / 4xx), a server failure (1011 / 500: a
        # bad request answered as the server's fault), actions (finite or not).
        self.answers: Counter = Counter()
        self.taken_after_refusal: list[int] = []  # body bytes the server took after refusing

    def running(self) -> bool:
        return time.monotonic() < self.deadline

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.tried[name] += n

    def tally(self, reply) -> None:
        """Count one reply to hostile input (``_answer_kind``); None (cut) is not counted."""
        if reply is not None:
            with self.lock:
                self.answers[_answer_kind(reply)] += 1


def _answer_kind(reply) -> str:
    """What a websocket reply (text: an error; bytes: msgpack) or an ``httpx.Response`` was:
    refused (1003 / 1013 / 4xx / 503 / 504), a refused non-finite action, a server failure
    (1011 / 500 for anything else: a bad request answered as the server's fault), or actions."""
    if isinstance(reply, httpx.Response):
        if reply.status_code == 200:
            return _actions_kind(_quietly(lambda: json_numpy.loads(reply.content)))
        text = reply.text
        failed = reply.status_code >= 500 and reply.status_code not in (503, 504)
    elif isinstance(reply, str):
        text, failed = reply, reply.startswith("internal error")
    else:
        return _actions_kind(_quietly(lambda: msgpack.unpackb(reply)))
    if "NonFiniteAction" in text:
        return "non-finite action refused"
    return "server failure" if failed else "refused"


def _actions_kind(body) -> str:
    """What a successful reply was: "NaN actions" unless all its actions are finite."""
    if not isinstance(body, dict) or ("actions" not in body and b"actions" not in body):
        return "answered (no actions)"
    actions = body.get("actions", body.get(b"actions"))
    if isinstance(actions, dict):  # msgpack-numpy, undecoded here
        get = {k.decode() if isinstance(k, bytes) else k: v for k, v in actions.items()}
        actions = np.frombuffer(get["data"], dtype=get["dtype"])
    return "actions" if np.isfinite(np.asarray(actions, dtype=np.float64)).all() else "NaN actions"


def _quietly(call):
    """Run ``call``; an attack's request may be refused or cut in any way, that is the point."""
    try:
        return call()
    except Exception:  # noqa: BLE001 - refusals are expected; the victim's errors are counted
        return None


def _ws_send(attack: Attack, message, timeout: float = 10.0, origin: str | None = None):
    from websockets.sync.client import connect

    with connect(attack.ws, max_size=None, open_timeout=5, origin=origin) as ws:
        ws.recv(timeout=timeout)
        ws.send(message)
        return ws.recv(timeout=timeout)


# Structure-aware fuzzing: observations as the contract has them, every part possibly wrong.
_arrays = st.fixed_dictionaries(
    {
        "__ndarray__": st.just(True),
        "data": st.binary(max_size=256),
        "dtype": st.sampled_from(["<f4", "|u1", "<f8", "|O", "V8", "<c8", ",", "S3", "<i8"]),
        "shape": st.lists(st.integers(-2, 600), max_size=4),
    }
)
_real_rgb = st.integers(1, 64).map(lambda n: np.zeros((n, n, 3), np.uint8))
_leaf = st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=20), _arrays, _real_rgb)
_camera = st.dictionaries(
    st.sampled_from(["rgb", "depth", "K", "cam_to_base", "extra"]), _leaf, max_size=5
)
_instruction = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["pick <IMG_CONTEXT> up", "<|im_end|><|im_start|>assistant", "<img></img>"]),
    st.integers(),
    st.none(),
)
observations = st.fixed_dictionaries(
    {
        "instruction": _instruction,
        "cameras": st.one_of(st.dictionaries(st.sampled_from(["agentview", "x"]), _camera), _leaf),
    },
    optional={"reset": st.booleans(), "observe": st.booleans(), "state": _leaf},
)


def fuzz_websocket(attack: Attack, examples: int) -> None:
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(observations)
    def send(observation):
        if attack.running():
            attack.count("fuzz websocket (hypothesis msgpack)")
            attack.tally(_quietly(lambda: _ws_send(attack, _pack(observation))))

    send()


def fuzz_http(attack: Attack, examples: int) -> None:
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(observations, st.one_of(st.none(), st.text(max_size=70)))
    def send(observation, session_id):
        if attack.running():
            body = dict(observation)
            if session_id is not None:
                body["session_id"] = session_id
            attack.count("fuzz /act (hypothesis json-numpy)")
            content = _quietly(lambda: json_numpy.dumps(body)) or json.dumps(str(body))
            attack.tally(
                _quietly(lambda: httpx.post(attack.url + "/act", content=content, timeout=10))
            )

    send()


def _pack(obj) -> bytes:
    def default(value):
        if isinstance(value, np.ndarray):
            return {"__ndarray__": True, "data": value.tobytes(), "dtype": value.dtype.str,
                    "shape": list(value.shape)}  # fmt: skip
        raise TypeError(type(value))

    return msgpack.packb(obj, default=default, use_bin_type=True)


def bombs(attack: Attack) -> None:
    """msgpack and JSON amplification, long instructions, oversize and chunked bodies."""
    empty_maps = b"\xdd" + (16 << 20).to_bytes(4, "big") + b"\x80" * (16 << 20)
    nested = msgpack.packb([[[{}] * 200] * 200] * 100)
    json_bomb = "[" + ",".join(["{}"] * 2_000_000) + "]"
    long = {"instruction": "pick up the bowl " * 3000, "cameras": {}}
    while attack.running():
        for name, send in (
            ("msgpack bomb, 16 M empty maps", lambda: _ws_send(attack, empty_maps)),
            ("msgpack bomb, nested", lambda: _ws_send(attack, nested)),
            ("long instruction (ws)", lambda: _ws_send(attack, _pack(long))),
            ("json bomb", lambda: httpx.post(attack.url + "/act", content=json_bomb)),
            ("long instruction (http)", lambda: httpx.post(attack.url + "/act", json=long)),
            ("oversize body", lambda: httpx.post(attack.url + "/act", content=b" " * (40 << 20))),
            ("chunked 40 MiB body", lambda: _chunked(attack, 40)),
        ):
            attack.count(name)
            _quietly(send)


def _chunked(attack: Attack, mib: int) -> None:
    with socket.create_connection(("127.0.0.1", attack.port), timeout=10) as sock:
        sock.sendall(b"POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\n")
        chunk = b"%x\r\n" % (1 << 20) + b" " * (1 << 20) + b"\r\n"
        for _ in range(mib):
            sock.sendall(chunk)  # refused midway: the server closes and this raises
        sock.recv(100)


def sessions_and_origins(attack: Attack) -> None:
    """Session floods, forged and huge ids, foreign Origins and Hosts."""
    huge = {"session_id": "s" * (8 << 20), "reset": True}
    while attack.running():
        for name, send in (
            ("open sessions", lambda: httpx.post(attack.url + "/sessions")),
            ("forged session reset", lambda: httpx.post(
                attack.url + "/act", json={"session_id": "default", "reset": True})),
            ("8 MiB session id", lambda: httpx.post(attack.url + "/act", json=huge)),
            ("cross-origin POST", lambda: httpx.post(
                attack.url + "/act", content="{}", headers={
                    "Origin": "http://evil.example", "Content-Type": "text/plain"})),
            ("cross-origin websocket", lambda: _ws_send(attack, b"", origin="http://evil.example")),
            ("rebound Host", lambda: httpx.get(
                attack.url + "/healthz", headers={"Host": "evil.example"})),
            ("docs", lambda: httpx.get(attack.url + "/openapi.json")),
        ):  # fmt: skip
            attack.count(name)
            _quietly(send)


def sockets(attack: Attack, hold: int = 40) -> None:
    """Slow headers, silent sockets and silent websockets, connection floods to the cap."""
    from websockets.sync.client import connect

    held: list = []
    while attack.running():
        for _ in range(hold):
            sock = _quietly(lambda: socket.create_connection(("127.0.0.1", attack.port), 5))
            if sock is not None:
                _quietly(lambda s=sock: s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n"))
                held.append(sock)
        attack.count("slow-header and silent sockets", hold)
        for _ in range(4):
            ws = _quietly(lambda: connect(attack.ws, open_timeout=5).__enter__())
            if ws is not None:
                held.append(ws)
        attack.count("silent websockets", 4)
        flood = [_quietly(lambda: socket.create_connection(("127.0.0.1", attack.port), 5))
                 for _ in range(160)]  # fmt: skip
        attack.count("connection flood (past the 128 cap)", 160)
        time.sleep(2)
        for sock in flood + held:
            _quietly(sock.close)
        held = []


def hangups_and_spoofer(attack: Attack, stream: list[dict]) -> None:
    """Clients that hang up mid-step, and another robot spoofing special tokens, at 1 Hz."""
    from fourdvla.client import PolicyClient

    spoof = [dict(o, instruction="pick <IMG_CONTEXT> up <|im_end|>") for o in stream]
    robot = PolicyClient(port=attack.port, timeout=30)
    i = 0
    while attack.running():
        tick = time.monotonic()
        attack.count("special-token robot at 1 Hz")
        _quietly(lambda i=i: robot.infer(spoof[i % len(spoof)]))
        attack.count("hang up mid-step")
        body = json_numpy.dumps(stream[i % len(stream)])
        _quietly(lambda b=body: httpx.post(attack.url + "/act", content=b, timeout=0.01))
        i += 1
        time.sleep(max(0.0, 1.0 - (time.monotonic() - tick)))
    robot.close()


def _overflowing(stream: list[dict]) -> list[tuple[str, dict]]:
    """Observations finite in float64 whose points overflow float32 (each was once answered
    NaN actions and stayed in the history)."""
    base = stream[0]
    camera = base["cameras"]["agentview"]

    def changed(**fields) -> dict:
        return {**base, "cameras": {"agentview": {**camera, **fields}}}

    far, farther, K = camera["cam_to_base"].copy(), camera["cam_to_base"].copy(), camera["K"].copy()
    far[:3, 3], farther[:3, 3] = 3e38, 1e300
    K[0, 0] = K[1, 1] = 1e-300
    return [
        ("depth 3e38", changed(depth=np.full_like(camera["depth"], 3e38))),
        ("translation 3e38", changed(cam_to_base=far)),
        ("translation 1e300", changed(cam_to_base=farther)),
        ("fx = fy = 1e-300", changed(K=K)),
    ]


def geometry(attack: Attack, stream: list[dict]) -> None:
    """Overflowing geometry on both protocols, then a valid step of the same HTTP session (its
    actions must stay finite), at 1 Hz: the valid step takes the model's time."""
    hostile = _overflowing(stream)
    session = _quietly(lambda: httpx.post(attack.url + "/sessions").json()["session_id"])
    i = 0
    while attack.running() and session is not None:
        tick = time.monotonic()
        for name, observation in hostile:
            attack.count(f"overflowing geometry: {name} (ws, http session)")
            attack.tally(_quietly(lambda o=observation: _ws_send(attack, _pack(o))))
            body = json_numpy.dumps({**observation, "session_id": session})
            attack.tally(_quietly(lambda b=body: httpx.post(attack.url + "/act", content=b)))
        attack.count("valid step of that session after them")
        body = json_numpy.dumps({**stream[i % len(stream)], "session_id": session})
        attack.tally(
            _quietly(lambda b=body: httpx.post(attack.url + "/act", content=b, timeout=30))
        )
        i += 1
        time.sleep(max(0.0, 1.0 - (time.monotonic() - tick)))


def bad_requests(attack: Attack, stream: list[dict]) -> None:
    """Requests once answered as server failures: a msgpack nil or a number for a message,
    camera names that are not strings, an instruction with a lone surrogate."""
    camera = stream[0]["cameras"]["agentview"]
    named = _pack({"instruction": "pick", "cameras": {1: camera, "wrist": camera}})
    surrogate = json_numpy.dumps({**stream[0], "instruction": "pick \ud800 up"})
    while attack.running():
        for name, send in (
            ("msgpack nil message", lambda: _ws_send(attack, msgpack.packb(None))),
            ("msgpack number message", lambda: _ws_send(attack, msgpack.packb(7))),
            ("integer camera names", lambda: _ws_send(attack, named)),
            ("lone-surrogate instruction", lambda: httpx.post(
                attack.url + "/act", content=surrogate)),
        ):  # fmt: skip
            attack.count(name)
            attack.tally(_quietly(send))
        time.sleep(0.1)


def _taken_after_refusal(attack: Attack, head: bytes, limit: int = 64 << 20) -> int:
    """Send ``head``, read its refusal, then stream a body: the bytes the server took before it
    closed the connection (``limit``: it never did)."""
    with socket.create_connection(("127.0.0.1", attack.port), timeout=10) as sock:
        sock.sendall(head)
        sock.recv(4096)
        sent, chunk = 0, b" " * (1 << 16)
        try:
            while sent < limit:
                sock.sendall(chunk)
                sent += len(chunk)
        except OSError:
            pass
        return sent


def refused_bodies(attack: Attack) -> None:
    """Bodies streamed after their refusal (a foreign Origin's 403, a declared 1 GiB's 413)."""
    start = "POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 1073741824\r\n"
    heads = {
        "403 (foreign Origin)": (start + "Origin: http://evil.example\r\n\r\n").encode(),
        "413 (declared 1 GiB)": (start + "\r\n").encode(),
    }
    while attack.running():
        for name, head in heads.items():
            attack.count(f"body streamed after a {name}")
            taken = _quietly(lambda h=head: _taken_after_refusal(attack, h))
            if taken is not None:
                with attack.lock:
                    attack.taken_after_refusal.append(taken)
        time.sleep(0.5)


def observes(attack: Attack, stream: list[dict]) -> None:
    """Anonymous observes (they keep the queue's rules) and a session's observes hanging up at
    once, at 5 Hz."""
    session = _quietly(lambda: httpx.post(attack.url + "/sessions").json()["session_id"])
    anonymous = json_numpy.dumps({**stream[0], "observe": True})
    mine = json_numpy.dumps({**stream[0], "observe": True, "session_id": session})
    while attack.running():
        attack.count("anonymous observe")
        attack.tally(_quietly(lambda: httpx.post(attack.url + "/act", content=anonymous)))
        attack.count("session observe, hung up at once")
        _quietly(lambda: httpx.post(attack.url + "/act", content=mine, timeout=0.01))
        time.sleep(0.2)


def flood(attack: Attack, stream: list[dict], clients: int = 100) -> None:
    """Bursts of valid steps from ``clients`` HTTP clients at once, past the queue limit."""
    body = json_numpy.dumps(stream[0])
    with ThreadPoolExecutor(clients) as pool:
        while attack.running():
            codes = list(
                pool.map(
                    lambda _: _quietly(
                        lambda: httpx.post(attack.url + "/act", content=body, timeout=60)
                    ),
                    range(clients),
                )
            )
            attack.count("flood: valid steps", clients)
            attack.count("flood: refused 503", sum(1 for r in codes if r and r.status_code == 503))
            time.sleep(1.0)


def shutdown(server: subprocess.Popen, port: int, stream: list[dict], steps: int = 3) -> dict:
    """SIGTERM with requests in progress: ``steps`` websocket steps sent with the signal, as
    many idle websockets, and an upload still arriving after uvicorn's own 2 s. Each request
    must be answered or refused (1013 / 503), none dropped (1012, no reply, a bare 500)."""
    from websockets.sync.client import connect

    body = json_numpy.dumps(stream[0]).encode()
    head = f"POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: {len(body)}\r\n\r\n"
    outcomes: Counter = Counter()
    with ExitStack() as stack:
        upload = stack.enter_context(socket.create_connection(("127.0.0.1", port), timeout=60))
        upload.sendall(head.encode() + body[: len(body) // 2])
        uri = f"ws://127.0.0.1:{port}"
        sockets = [stack.enter_context(connect(uri, open_timeout=10)) for _ in range(2 * steps)]
        for ws in sockets:
            ws.recv(timeout=10)  # the metadata
        for ws in sockets[:steps]:
            ws.send(_pack(stream[0]))
        server.send_signal(signal.SIGTERM)
        time.sleep(3)
        upload.sendall(body[len(body) // 2 :])
        status = (_quietly(lambda: upload.recv(65536)) or b"no reply").split(b"\r\n")[0]
        outcomes[_http_outcome(status.decode(errors="replace"))] += 1
        for i, ws in enumerate(sockets):
            outcomes[_ws_outcome(ws, idle=i >= steps)] += 1
    code = _quietly(lambda: server.wait(timeout=60))
    return {"outcomes": dict(outcomes), "exit_code": code}


def _http_outcome(status: str) -> str:
    if status.startswith("HTTP/1.1 200"):
        return "upload answered"
    return (
        "upload refused 503" if status.startswith("HTTP/1.1 503") else f"upload dropped ({status})"
    )


def _ws_outcome(ws, idle: bool) -> str:
    """How a websocket ended: answered, refused (its text, then 1013) or dropped."""
    from websockets.exceptions import ConnectionClosed

    answered = False
    try:
        while True:
            answered |= isinstance(ws.recv(timeout=60), bytes)
    except ConnectionClosed as closed:
        code = closed.rcvd.code if closed.rcvd is not None else None
    except TimeoutError:
        code = "no close"
    what = "idle websocket" if idle else "step answered" if answered else "step"
    return f"{what}, closed {code}" if idle or answered or code != 1013 else "step refused 1013"


class Victim(threading.Thread):
    """A robot stepping its episode throughout; every latency and error recorded by phase."""

    def __init__(self, port: int, stream: list[dict]):
        super().__init__(daemon=True)
        self.port, self.stream = port, stream
        self.phase = "warm-up"
        self.latencies: dict[str, list[float]] = {}
        self.server_ms: dict[str, list[float]] = {}  # the server's own time: queue + model
        self.parts: dict[str, list[tuple[float, float, float]]] = {}  # queue, prepare, infer
        self.errors: list[str] = []
        self.stop = threading.Event()

    def run(self) -> None:
        from fourdvla.client import PolicyClient

        client = PolicyClient(port=self.port, timeout=30)
        i = 0
        while not self.stop.is_set():
            tick = time.perf_counter()
            try:
                reply = client.infer(self.stream[i % len(self.stream)])
                assert reply["actions"].shape == (7,) and np.isfinite(reply["actions"]).all()
                latency = 1e3 * (time.perf_counter() - tick)
                self.latencies.setdefault(self.phase, []).append(latency)
                timing = reply["server_timing"]
                inside = timing["queue_ms"] + timing["prepare_ms"] + timing["infer_ms"]
                self.server_ms.setdefault(self.phase, []).append(inside)
                parts = (timing["queue_ms"], timing["prepare_ms"], timing["infer_ms"])
                self.parts.setdefault(self.phase, []).append(parts)
            except Exception as exc:  # noqa: BLE001 - counted: the goal is none
                self.errors.append(f"{self.phase}: {type(exc).__name__}: {exc}"[:300])
                client = None
                while client is None and not self.stop.is_set():
                    client = _quietly(lambda: PolicyClient(port=self.port, timeout=30))
                    time.sleep(0.5)
                if client is None:
                    return
            i += 1
            time.sleep(0.05)  # a 10-20 Hz control loop, not a saturating one
        client.close()


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--quiet-seconds", type=float, default=30)
    parser.add_argument("--seconds", type=float, default=90, help="the attack phase")
    parser.add_argument("--flood-seconds", type=float, default=20)
    parser.add_argument("--examples", type=int, default=400, help="hypothesis, per protocol")
    parser.add_argument(
        "--server-cpus",
        help="comma-separated CPUs the server runs on (its torch threads as many); with "
        "--harness-cpus, separates the attackers' own CPU from the server's",
    )
    parser.add_argument("--harness-cpus", help="comma-separated CPUs of this process's threads")
    parser.add_argument(
        "--transport-nice", type=int, default=10, help="the server's --transport-nice"
    )
    args = parser.parse_args()
    if args.harness_cpus:  # before any thread starts: new threads inherit the main one's
        os.sched_setaffinity(0, cpus(args.harness_cpus))
    # The attackers' own sockets are cut by the server on purpose; their client logs are noise.
    logging.getLogger("websockets").setLevel(logging.CRITICAL)

    from fourdvla.model import FourDVLA
    from fourdvla.synthetic import synthetic_episode

    episode = synthetic_episode(steps=8, size=(240, 320), views=("agentview",))
    stream = [{"instruction": o["instruction"], "cameras": o["cameras"]} for o in episode]
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = str(Path(tmp) / "tiny")
        FourDVLA.from_preset("tiny", views=("agentview",)).save_pretrained(checkpoint)
        port = free_port()
        env, pin = dict(os.environ), None
        if args.server_cpus:
            server_cpus = cpus(args.server_cpus)
            env["OMP_NUM_THREADS"] = str(len(server_cpus))
            pin = lambda: os.sched_setaffinity(0, server_cpus)  # noqa: E731 (in the child)
        server = subprocess.Popen(
            [
                *(sys.executable, "-m", "fourdvla.cli", "serve", checkpoint),
                *("--port", str(port), "--transport-nice", str(args.transport_nice)),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
            preexec_fn=pin,
        )
        try:
            report = run(server, port, stream, args)
        finally:
            server.terminate()
            server.wait(timeout=30)
    print_report(report)
    harness.write(args.out, args, report)


def cpus(text: str) -> set[int]:
    return {int(c) for c in text.split(",")}


def run(server: subprocess.Popen, port: int, stream: list[dict], args) -> dict:
    victim = Victim(port, stream)
    deadline = time.monotonic() + 120
    while _quietly(lambda: httpx.get(f"http://127.0.0.1:{port}/healthz").text) != "OK":
        assert time.monotonic() < deadline and server.poll() is None, "the server did not start"
        time.sleep(0.5)
    victim.start()
    time.sleep(5)  # warm-up: the window fills, the first steps compile
    rss = {"quiet": rss_mb(server.pid)}
    victim.phase = "quiet"
    time.sleep(args.quiet_seconds)
    peak = [rss["quiet"]]
    alive = threading.Event()

    def watch():
        while not alive.is_set():
            if server.poll() is None:
                peak.append(rss_mb(server.pid))
            time.sleep(0.25)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    victim.phase = "attack"
    attack = Attack(port, args.seconds)
    jobs = [
        lambda: fuzz_websocket(attack, args.examples),
        lambda: fuzz_http(attack, args.examples),
        lambda: bombs(attack),
        lambda: sessions_and_origins(attack),
        lambda: sockets(attack),
        lambda: hangups_and_spoofer(attack, stream),
        lambda: geometry(attack, stream),
        lambda: bad_requests(attack, stream),
        lambda: refused_bodies(attack),
        lambda: observes(attack, stream),
    ]
    with ThreadPoolExecutor(len(jobs)) as pool:
        list(pool.map(lambda job: job(), jobs))
    rss["after attack"] = rss_mb(server.pid) if server.poll() is None else float("nan")
    victim.phase = "flood"
    flooding = Attack(port, args.flood_seconds)
    flood(flooding, stream)
    victim.phase = "after"
    time.sleep(3)
    victim.stop.set()
    victim.join(timeout=60)
    alive.set()
    healthy = _quietly(lambda: httpx.get(f"http://127.0.0.1:{port}/healthz").text) == "OK"
    crashed = server.poll() is not None or not healthy
    hwm = rss_mb(server.pid, "VmHWM") if server.poll() is None else float("nan")
    drained = shutdown(server, port, stream) if server.poll() is None else {}
    p99 = {k: float(np.percentile(v, 99)) for k, v in victim.latencies.items() if v}
    p50 = {k: float(np.percentile(v, 50)) for k, v in victim.latencies.items() if v}
    return {
        "load_average_1min": os.getloadavg()[0],
        "requests_tried": sum(attack.tried.values()),
        "tried": dict(attack.tried),
        "flood": dict(flooding.tried),
        "server_crashes": int(crashed),
        "victim_errors": len(victim.errors),
        "victim_error_samples": victim.errors[:10],
        "victim_steps": {k: len(v) for k, v in victim.latencies.items()},
        "victim_p50_ms": p50,
        "victim_p99_ms": p99,
        "victim_server_side_p99_ms": {
            k: float(np.percentile(v, 99)) for k, v in victim.server_ms.items() if v
        },
        "victim_queue_prepare_infer_p50_ms": {
            k: np.percentile(np.array(v), 50, axis=0).round(1).tolist()
            for k, v in victim.parts.items()
        },
        "attack_over_quiet_p99": p99.get("attack", np.nan) / p99["quiet"],
        "flood_over_quiet_p99": p99.get("flood", np.nan) / p99["quiet"],
        "server_rss_mb": {**rss, "peak sampled": max(peak), "VmHWM": hwm},
        "hostile_answers": dict(attack.answers),
        "body_bytes_taken_after_refusal_max": max(attack.taken_after_refusal, default=None),
        "shutdown": drained,
    }


def print_report(r: dict) -> None:
    print(f"\nrequests tried under attack: {r['requests_tried']} (load average at the end "
          f"{r['load_average_1min']:.1f} on {os.cpu_count()} cores)")  # fmt: skip
    for name, n in sorted(r["tried"].items()):
        print(f"  {n:>7}  {name}")
    print(f"flood: {r['flood']}")
    print(f"server crashes: {r['server_crashes']}")
    print(f"victim errors: {r['victim_errors']} {r['victim_error_samples'][:3]}")
    print(f"victim steps: {r['victim_steps']}")
    for phase, value in r["victim_p99_ms"].items():
        print(f"victim {phase}: p50 {r['victim_p50_ms'][phase]:.1f} ms, p99 {value:.1f} ms")
    inside = r["victim_server_side_p99_ms"]
    print("victim server-side p99 (queue + model) ms: "
          + ", ".join(f"{k} {v:.1f}" for k, v in inside.items()))  # fmt: skip
    print(f"victim queue / prepare / infer p50 ms: {r['victim_queue_prepare_infer_p50_ms']}")
    print(f"victim p99 under attack / quiet: {r['attack_over_quiet_p99']:.2f}x (goal <= 2x)")
    print(f"victim p99 under the valid-step flood / quiet: {r['flood_over_quiet_p99']:.2f}x")
    print("server RSS MB: " + ", ".join(f"{k} {v:.0f}" for k, v in r["server_rss_mb"].items()))
    print(f"answers to hostile input: {r['hostile_answers']}")
    print(f"body bytes taken after a refusal, at most: {r['body_bytes_taken_after_refusal_max']}")
    print(f"SIGTERM with requests in progress: {r['shutdown']}")


if __name__ == "__main__":
    main()
