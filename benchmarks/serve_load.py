"""Policy server under load: requests/s and p50 / p99 latency for 1, 4 and 16 concurrent clients
on loopback, with and without batching, against in-process ``FourDVLAPolicy.step`` in the same
run. A bounded run: every client sends ``--requests`` observations, then it stops.

The server runs in its own process (``fourdvla serve``, the tiny model by default); the clients
are threads of this process using ``fourdvla.client.PolicyClient``, each its own episode.

    python benchmarks/serve_load.py --out benchmarks/results/serve_load.json

``--adapters`` measures instead what each peer adapter adds per request beside the native
protocol, in one run: a native server and an adapter server of the same tiny model side by side,
requests alternated between them (paired: both see the machine at the same moment), each peer
with its own client (openpi's ``WebsocketClientPolicy`` with its LIBERO harness's messages;
OpenVLA-style json-numpy ``/act`` bodies), the native one with the same images and the
calibration the adapter fills in. Per request: the client latency less the server's own time
(queue + prepare + forward; OpenVLA's bare reply carries no timing, so there the latency itself),
and the adapter's conversion alone, timed in process.

    python benchmarks/serve_load.py --adapters --requests 40 \\
        --out benchmarks/results/serve_adapters.json
"""

from __future__ import annotations

import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import harness
import numpy as np


def percentile(values, q):
    return float(np.percentile(np.asarray(values), q))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load(port: int, clients: int, requests: int, stream: list[dict]) -> dict:
    from fourdvla.client import PolicyClient

    latencies: list[float] = []
    server: list[float] = []  # the server's own time per request: queue + prepare + infer
    lock = threading.Lock()
    connections = [PolicyClient(port=port) for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def run(client):
        barrier.wait()
        mine, inside = [], []
        for i in range(requests):
            tick = time.perf_counter()
            timing = client.infer(stream[i % len(stream)])["server_timing"]
            mine.append(1e3 * (time.perf_counter() - tick))
            inside.append(timing["queue_ms"] + timing["prepare_ms"] + timing["infer_ms"])
        with lock:
            latencies.extend(mine)
            server.extend(inside)

    threads = [threading.Thread(target=run, args=(c,)) for c in connections]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    for c in connections:
        c.close()
    return {
        "clients": clients,
        "requests_per_s": clients * requests / wall,
        "p50_ms": percentile(latencies, 50),
        "p99_ms": percentile(latencies, 99),
        "server_p50_ms": percentile(server, 50),
        # What the trip adds beyond the server's own work: sockets, websocket framing, msgpack.
        "transport_p50_ms": percentile(np.subtract(latencies, server), 50),
    }


def paired(port: int, policy, stream: list[dict], requests: int) -> dict:
    """One client, alternating an in-process ``policy.step`` and a server request on the same
    observation: the two see the same machine at the same moment, so their difference is the
    serving overhead even when the machine's speed drifts (a shared 2-core VM's does)."""
    from fourdvla.client import PolicyClient

    client = PolicyClient(port=port)
    local, remote, transport = [], [], []
    for i in range(requests + len(stream)):
        observation = stream[i % len(stream)]
        # Alternate which goes first: whichever runs second finds the other's threads winding
        # down on the shared cores.
        order = ("local", "remote") if i % 2 == 0 else ("remote", "local")
        for which in order:
            tick = time.perf_counter()
            if which == "local":
                policy.step(observation)
                local_ms = 1e3 * (time.perf_counter() - tick)
            else:
                timing = client.infer(observation)["server_timing"]
                remote_ms = 1e3 * (time.perf_counter() - tick)
        if i < len(stream):
            continue  # warm-up: the server's window fills
        local.append(local_ms)
        remote.append(remote_ms)
        inside = timing["queue_ms"] + timing["prepare_ms"] + timing["infer_ms"]
        transport.append(remote[-1] - inside)
    client.close()
    return {
        "in_process_p50_ms": percentile(local, 50),
        "server_p50_ms": percentile(remote, 50),
        "overhead_p50_ms": percentile(np.subtract(remote, local), 50),
        "transport_p50_ms": percentile(transport, 50),
    }


def start_server(checkpoint: str, *options: str) -> tuple[subprocess.Popen, int]:
    port = free_port()
    command = [sys.executable, "-m", "fourdvla.cli", "serve", checkpoint, "--port", str(port)]
    server = subprocess.Popen(
        [*command, "--max-batch", "1", *options],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return server, port


def harness_messages(frames: list[dict]) -> tuple[list[dict], list[dict], dict]:
    """openpi's LIBERO harness messages of ``frames`` (256 x 256, upright), the native messages
    of the same 224 x 224 images with the K and poses the adapter would fill in, and the
    calibration file both servers read."""
    from openpi_client import image_tools
    from scipy.spatial.transform import Rotation

    from fourdvla.geometry import resize_intrinsics

    turn = Rotation.from_euler("xyz", [np.pi, 0, 0.3])  # the hand, pointing down
    base_in_world = np.array([-0.66, 0.0, 0.912])  # LIBERO's
    first = frames[0]
    ee = np.eye(4)
    ee[:3, :3], ee[:3, 3] = turn.as_matrix(), first["state"]
    world_to_base = np.eye(4)
    world_to_base[:3, 3] = -base_in_world
    wrist = first["cameras"]["wrist"]
    cameras = {
        "agentview": {
            "image_size": [256, 256],
            "K": first["cameras"]["agentview"]["K"].tolist(),
            "cam_to_base": first["cameras"]["agentview"]["cam_to_base"].tolist(),
        },
        "wrist": {
            "image_size": [256, 256],
            "K": wrist["K"].tolist(),
            "cam_to_ee": (np.linalg.inv(ee) @ wrist["cam_to_base"]).tolist(),
        },
    }
    calibration = {"cameras": cameras, "end_effector": {"state_to_base": world_to_base.tolist()}}
    openpi, native = [], []
    for frame in frames:
        images = {}
        for view in ("agentview", "wrist"):
            turned = np.ascontiguousarray(frame["cameras"][view]["rgb"][:, ::-1])
            images[view] = image_tools.resize_with_pad(turned, 224, 224)
        state = [*(frame["state"] + base_in_world), *turn.as_rotvec(), 0.039, -0.039]
        openpi.append(
            {
                "observation/image": images["agentview"],
                "observation/wrist_image": images["wrist"],
                "observation/state": np.array(state),
                "prompt": frame["instruction"],
            }
        )
        native.append(
            {
                "instruction": frame["instruction"],
                "cameras": {
                    view: {
                        "rgb": np.ascontiguousarray(images[view][:, ::-1]),
                        "K": resize_intrinsics(frame["cameras"][view]["K"], (256, 256), (224, 224)),
                        "cam_to_base": frame["cameras"][view]["cam_to_base"],
                    }
                    for view in ("agentview", "wrist")
                },
            }
        )
    return openpi, native, calibration


def conversion_ms(work, items: list, repeats: int = 3) -> float:
    """p50 of one call of ``work`` per item, in milliseconds."""
    times = []
    for _ in range(repeats):
        for item in items:
            tick = time.perf_counter()
            work(item)
            times.append(1e3 * (time.perf_counter() - tick))
    return percentile(times, 50)


def adapters(requests: int, tmp: Path) -> dict:
    """What each adapter adds per request beside the native protocol (see the docstring)."""
    import httpx
    import json_numpy
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from fourdvla.client import PolicyClient
    from fourdvla.model import FourDVLA
    from fourdvla.synthetic import synthetic_episode

    frames = synthetic_episode(steps=requests, size=(256, 256))
    openpi, native, calibration = harness_messages(frames)
    cams = tmp / "cams.json"
    cams.write_text(json.dumps(calibration))
    two, one = str(tmp / "two"), str(tmp / "one")
    two_views = FourDVLA.from_preset("tiny", views=("agentview", "wrist"), chunk=5)
    two_views.save_pretrained(two)
    one_view = FourDVLA.from_preset("tiny", views=("agentview",))
    one_view.save_pretrained(one)
    one_file = tmp / "one.json"
    one_file.write_text(json.dumps({"cameras": {"agentview": calibration["cameras"]["agentview"]}}))
    results = {}

    def paired(send_native, send_peer) -> dict:
        native_ms, peer_ms = [], []
        for i in range(requests):
            order = (0, 1) if i % 2 == 0 else (1, 0)  # whichever runs second finds the cores busy
            for which in order:
                (native_ms if which == 0 else peer_ms).append((send_native, send_peer)[which](i))
        warm = min(5, requests // 4)  # the first steps compile and fill the window
        native_ms, peer_ms = native_ms[warm:], peer_ms[warm:]
        return {
            "native_p50_ms": percentile(native_ms, 50),
            "adapter_p50_ms": percentile(peer_ms, 50),
            "difference_p50_ms": percentile(np.subtract(peer_ms, native_ms), 50),
            "difference_iqr_ms": [percentile(np.subtract(peer_ms, native_ms), q) for q in (25, 75)],
        }

    def beyond_server(reply: dict, tick: float) -> float:
        t = reply["server_timing"]
        return 1e3 * (time.perf_counter() - tick) - (
            t["queue_ms"] + t["prepare_ms"] + t["infer_ms"]
        )

    servers = [
        start_server(two, "--cameras", str(cams)),
        start_server(two, "--adapter", "openpi-libero", "--cameras", str(cams)),
    ]
    try:
        ours = PolicyClient(port=servers[0][1], retries=120, retry_wait=0.5)
        PolicyClient(port=servers[1][1], retries=120, retry_wait=0.5).close()  # up
        theirs = WebsocketClientPolicy(host="127.0.0.1", port=servers[1][1])

        def send_native(i):
            tick = time.perf_counter()
            return beyond_server(ours.infer(native[i]), tick)

        def send_openpi(i):
            tick = time.perf_counter()
            return beyond_server(theirs.infer(openpi[i]), tick)

        results["openpi-libero"] = {
            "measure": "client latency less the server's own time",
            **paired(send_native, send_openpi),
        }
        ours.close()
    finally:
        for server, _ in servers:
            server.terminate()
            server.wait()

    servers = [
        start_server(one, "--cameras", str(one_file)),
        start_server(one, "--adapter", "openvla", "--cameras", str(one_file)),
    ]
    try:
        PolicyClient(port=servers[0][1], retries=120, retry_wait=0.5).close()
        PolicyClient(port=servers[1][1], retries=120, retry_wait=0.5).close()
        urls = [f"http://127.0.0.1:{port}" for _, port in servers]
        sessions = [httpx.post(url + "/sessions").json()["session_id"] for url in urls]

        def post(which: int, body: dict) -> float:
            text = json_numpy.dumps({**body, "session_id": sessions[which]})
            tick = time.perf_counter()
            reply = httpx.post(urls[which] + "/act", content=text, timeout=60)
            reply.raise_for_status()
            return 1e3 * (time.perf_counter() - tick)

        def flat(i):  # the native flat form of the same image, with its calibration
            camera = native[i]["cameras"]["agentview"]
            body = {"image": camera["rgb"], "K": camera["K"], "cam_to_base": camera["cam_to_base"]}
            return post(0, {**body, "instruction": native[i]["instruction"]})

        def openvla(i):
            camera = native[i]["cameras"]["agentview"]
            return post(
                1,
                {
                    "image": camera["rgb"],
                    "instruction": native[i]["instruction"],
                    "unnorm_key": "x",
                },
            )

        results["openvla"] = {
            "measure": "client latency (the reply carries no timing)",
            **paired(flat, openvla),
        }
    finally:
        for server, _ in servers:
            server.terminate()
            server.wait()

    results["conversion_ms"] = conversions(
        native, openpi, calibration, two_views, one_view, json.loads(one_file.read_text())
    )
    return results


def conversions(native, openpi, calibration, two_views, one_view, one_file) -> dict:
    """The admission work before a step is queued (decode, adapt, fill in the calibration),
    in process: p50 ms per request for each protocol."""
    import json_numpy

    from fourdvla.calibration import parse_calibration
    from fourdvla.serve import wire
    from fourdvla.serve.adapters import make_adapter

    full, single = parse_calibration(calibration), parse_calibration(one_file)
    ours = make_adapter("native", two_views, full).websocket_observation
    theirs = make_adapter("openpi-libero", two_views, full).websocket_observation
    flat = make_adapter("native", one_view).http_observation
    openvla = make_adapter("openvla", one_view, single).http_observation

    def body(message: dict, *keys: str) -> str:
        camera = message["cameras"]["agentview"]
        return json_numpy.dumps(
            {"image": camera["rgb"], **{k: camera[k] for k in keys}, "instruction": "pick"}
        )

    return {
        "native websocket": conversion_ms(
            lambda d: ours(wire.unpack(d)), [wire.pack(m) for m in native]
        ),
        "openpi-libero": conversion_ms(
            lambda d: theirs(wire.unpack(d)), [wire.pack(m) for m in openpi]
        ),
        "native /act (flat form)": conversion_ms(
            lambda b: flat(wire.from_json(b)), [body(m, "K", "cam_to_base") for m in native]
        ),
        "openvla": conversion_ms(lambda b: openvla(wire.from_json(b)), [body(m) for m in native]),
    }


def print_adapters(report: dict) -> None:
    print(f"{'adapter':<14} {'native p50':>10} {'adapter p50':>11}  paired difference p50 (IQR)")
    for name in ("openpi-libero", "openvla"):
        r = report[name]
        low, high = r["difference_iqr_ms"]
        print(
            f"{name:<14} {r['native_p50_ms']:>8.2f}ms {r['adapter_p50_ms']:>9.2f}ms  "
            f"{r['difference_p50_ms']:+.2f} ms ({low:+.2f} .. {high:+.2f}): {r['measure']}"
        )
    for name, ms in report["conversion_ms"].items():
        print(f"conversion in process, {name}: {ms:.3f} ms")


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--checkpoint", help="a from_pretrained folder (default: a tiny model)")
    parser.add_argument("--requests", type=int, default=20, help="per client")
    parser.add_argument(
        "--max-wait-ms", type=float, default=5.0, help="the batching server's wait for more"
    )
    parser.add_argument(
        "--adapters", action="store_true", help="the peer adapters' overhead beside the native one"
    )
    args = parser.parse_args()
    if args.adapters:
        with tempfile.TemporaryDirectory() as tmp:
            report = adapters(args.requests, Path(tmp))
        print_adapters(report)
        harness.write(args.out, args, report)
        return

    from fourdvla.model import FourDVLA
    from fourdvla.policy import FourDVLAPolicy
    from fourdvla.synthetic import synthetic_episode

    episode = synthetic_episode(steps=8, size=(240, 320), views=("agentview",))
    stream = [{"instruction": o["instruction"], "cameras": o["cameras"]} for o in episode]
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint
        if checkpoint is None:
            checkpoint = str(Path(tmp) / "tiny")
            FourDVLA.from_preset("tiny", views=("agentview",)).save_pretrained(checkpoint)
        model = FourDVLA.from_pretrained(checkpoint)
        policy = FourDVLAPolicy(model)
        for obs in stream:  # warm up, fill the window
            policy.step(obs)
        local = []
        for i in range(args.requests):
            tick = time.perf_counter()
            policy.step(stream[i % len(stream)])
            local.append(1e3 * (time.perf_counter() - tick))
        rows = []
        for batching, max_batch in (("no batching", 1), ("batching", 16)):
            port = free_port()
            server = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "fourdvla.cli",
                    "serve",
                    checkpoint,
                    "--port",
                    str(port),
                    "--max-batch",
                    str(max_batch),
                    "--max-wait-ms",
                    str(args.max_wait_ms),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            try:
                if max_batch == 1:
                    pair = paired(port, FourDVLAPolicy(model), stream, args.requests)
                for clients in (1, 4, 16):
                    print(f"  {batching}, {clients} clients ...", flush=True)
                    rows.append({"mode": batching, **load(port, clients, args.requests, stream)})
            finally:
                server.terminate()
                server.wait()

    local_p50 = statistics.median(local)
    print(
        f"\nin-process FourDVLAPolicy.step: p50 {local_p50:.1f} ms, p99 "
        f"{percentile(local, 99):.1f} ms ({1e3 / local_p50:.1f} steps/s)"
    )
    print(f"{'mode':<12} {'clients':>7} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8}")
    for r in rows:
        print(
            f"{r['mode']:<12} {r['clients']:>7} {r['requests_per_s']:>8.1f} "
            f"{r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f}"
        )
    print(
        f"loopback overhead at one client, paired with in-process steps: "
        f"{pair['overhead_p50_ms']:.1f} ms per request (goal < 5 ms; server "
        f"{pair['server_p50_ms']:.1f} ms, in process {pair['in_process_p50_ms']:.1f} ms); "
        f"transport alone (client latency less the server's own time) "
        f"{pair['transport_p50_ms']:.1f} ms"
    )
    for clients in (4, 16):
        plain = next(r for r in rows if r["mode"] == "no batching" and r["clients"] == clients)
        batched = next(r for r in rows if r["mode"] == "batching" and r["clients"] == clients)
        gain = batched["requests_per_s"] / plain["requests_per_s"]
        print(f"batching at {clients} clients: {gain:.2f}x the throughput")
    harness.write(
        args.out,
        args,
        rows,
        in_process_p50_ms=local_p50,
        in_process_p99_ms=percentile(local, 99),
        one_client_paired=pair,
    )


if __name__ == "__main__":
    main()
