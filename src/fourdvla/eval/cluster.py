"""Evaluation on a Ray cluster with the model on a GPU node and the simulators on CPU nodes (the
ray extra): one actor asking for ``Backend.model_gpus`` GPUs serves the checkpoint with
``fourdvla serve``'s application (its batcher runs the steps of every simulator that arrive
together as one forward pass), and the simulator workers, asking for CPUs only, act through it
over the websocket, as ``eval --server`` does (``fourdvla.eval.remote``).

The server binds its node's address with an API key made for the run, which reaches the workers
in ``EvalSettings.api_key``; it names the checkpoint and its weights' sha256, so the report and
the resume check see the same model as an evaluation in process. It loads the model as the
settings say (``dtype``; ``device`` "cuda" where Ray gave it a GPU). The batched path's own host
(``fourdvla.eval.batched``) listens on one machine's socket, so on Ray this replaces it.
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

from fourdvla.eval.runner import EvalSettings, checkpoint_hash, dtype_name, load_model
from fourdvla.jobs import Backend, session

START_S = 120.0  # loading a large checkpoint onto a GPU takes a while


class PolicyServer:
    """A Ray actor serving ``settings.checkpoint`` on its node until it is killed; ``clients``:
    the simulator workers, which the batch, queue and connection limits make room for."""

    def __init__(self, settings: EvalSettings, api_key: str, clients: int):
        import uvicorn  # the serve extra

        from fourdvla.serve.config import ServeConfig  # the serve extra
        from fourdvla.serve.server import create_app  # the serve extra: fastapi
        from fourdvla.serve.transport import uvicorn_config  # the serve extra

        if ray.get_gpu_ids():  # Ray set CUDA_VISIBLE_DEVICES to the GPUs it gave
            settings = replace(settings, device="cuda")
        model = load_model(settings)
        self.model = {"device": str(model.device), "dtype": dtype_name(model.dtype)}
        host = ray.util.get_node_ip_address()
        config = ServeConfig(
            host=host,
            port=_free_port(host),
            api_key=api_key,
            max_batch=max(1, min(clients, 64)),
            max_queue=max(64, 2 * clients),
            max_connections=max(128, 2 * clients + 8),
        )
        checkpoint = settings.checkpoint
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

    def address(self) -> tuple[str, dict]:
        """Its websocket URI, and the device and dtype its model runs in."""
        return self.uri, self.model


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
            .remote(settings, key, clients)
        )
        try:
            uri, model = ray.get(server.address.remote())
            placed = {"ray_actor_gpus": backend.model_gpus, **model}
            yield replace(
                settings,
                server=uri,
                api_key=key,
                device="cpu",  # the server's own: the workers hold no model
                dtype="auto",
                batched=None,
                extra={**settings.extra, "model_server": placed},
            )
        finally:
            ray.kill(server)
