"""Evaluation on a Ray cluster with the model on a GPU node and the simulators on CPU nodes (the
ray extra): one actor asking for ``Backend.model_gpus`` GPUs serves the checkpoint with
``fourdvla serve``'s application (its batcher runs the steps of every simulator that arrive
together as one forward pass), and the simulator workers, asking for CPUs only, act through it
over the websocket, as ``eval --server`` does (``fourdvla.eval.remote``).

The server binds its node's address with an API key made for the run, which reaches the workers
in ``EvalSettings.api_key``; it names the checkpoint and its weights' sha256, so the report and
the resume check see the same model as an evaluation in process.
"""

from __future__ import annotations

import contextlib
import secrets
import socket
import sys
import threading
import time
from dataclasses import replace

import ray

from fourdvla.eval.runner import EvalSettings, checkpoint_hash
from fourdvla.jobs import Backend, session
from fourdvla.model import FourDVLA

START_S = 120.0  # loading a large checkpoint onto a GPU takes a while


class PolicyServer:
    """A Ray actor serving ``checkpoint`` on its node until it is killed; ``clients``: the
    simulator workers, which the batch, queue and connection limits make room for."""

    def __init__(self, checkpoint: str, api_key: str, clients: int, device: str):
        import uvicorn  # the serve extra

        from fourdvla.serve.config import ServeConfig  # the serve extra
        from fourdvla.serve.server import create_app  # the serve extra: fastapi
        from fourdvla.serve.transport import uvicorn_config  # the serve extra

        device = "cuda" if ray.get_gpu_ids() else device  # Ray set CUDA_VISIBLE_DEVICES
        model = FourDVLA.from_pretrained(checkpoint, device=device)
        host = ray.util.get_node_ip_address()
        config = ServeConfig(
            host=host,
            port=_free_port(host),
            api_key=api_key,
            max_batch=max(1, min(clients, 64)),
            max_queue=max(64, 2 * clients),
            max_connections=max(128, 2 * clients + 8),
        )
        about = {"checkpoint": checkpoint, "checkpoint_sha256": checkpoint_hash(checkpoint)}
        app = create_app(model, config, about=about)
        self.server = uvicorn.Server(uvicorn_config(app, config, log_level="warning"))
        threading.Thread(target=self.server.run, name="fourdvla-http", daemon=True).start()
        deadline = time.monotonic() + START_S
        while not self.server.started:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the policy server on {host} did not start")
            time.sleep(0.05)
        self.uri = f"ws://{host}:{config.port}"

    def address(self) -> str:
        return self.uri


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def served_on_ray(settings: EvalSettings, backend: Backend, workers: int):
    """``settings`` with ``server`` (and its key) set to a ``PolicyServer`` actor asking for
    ``backend.model_gpus`` GPUs, for the block; the actor is killed at its end."""
    with session(backend):
        resources = ray.cluster_resources()
        clients = workers or int(resources.get("CPU", 1) // backend.cpus)
        if backend.model_gpus > resources.get("GPU", 0):  # an autoscaler may add one yet
            print(
                f"waiting for a node with {backend.model_gpus:g} GPUs free to serve the model "
                f"(the cluster has {resources.get('GPU', 0):g} now)",
                file=sys.stderr,
            )
        key = secrets.token_urlsafe(32)
        server = (
            ray.remote(PolicyServer)
            .options(num_cpus=backend.cpus, num_gpus=backend.model_gpus, max_restarts=0)
            .remote(settings.checkpoint, key, clients, settings.device)
        )
        try:
            uri = ray.get(server.address.remote())
            extra = {**settings.extra, "model_server": f"Ray, {backend.model_gpus:g} GPUs"}
            yield replace(settings, server=uri, api_key=key, extra=extra)
        finally:
            ray.kill(server)
