"""A real server for the serving tests: ``fourdvla serve``'s application under uvicorn with the
library's settings (``uvicorn_config``), on a free loopback port, in a thread."""

import socket
import threading
import time

import httpx
import json_numpy
import numpy as np
import uvicorn

from fourdvla.serve.batcher import model_thread
from fourdvla.serve.config import ServeConfig
from fourdvla.serve.server import create_app
from fourdvla.serve.transport import uvicorn_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    """``create_app(model, ServeConfig(port=<free>, **options), executor, adapter, recorder,
    about)`` running until the ``with`` block ends; ``url`` is its HTTP(S) address, ``uri`` its
    websocket one."""

    def __init__(self, model, executor=None, adapter=None, recorder=None, about=None, **options):
        self.config = ServeConfig(port=free_port(), **options)
        self.app = create_app(model, self.config, executor, adapter, recorder, about)
        requests = self.app.state.requests
        config = uvicorn_config(self.app, self.config, requests, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.time() + 30
        while not self.server.started:
            assert time.time() < deadline, "the server did not start"
            time.sleep(0.02)
        secure = "s" if self.config.tls_certfile else ""
        self.url = f"http{secure}://127.0.0.1:{self.config.port}"
        self.uri = f"ws{secure}://127.0.0.1:{self.config.port}"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.server.should_exit = True
        self.thread.join(timeout=20)

    def act(self, observation: dict, timeout=60, **extra) -> httpx.Response:
        """One sessionless ``/act`` request, json-numpy encoded (``extra`` joins the body)."""
        body = json_numpy.dumps({**observation, **extra})
        return httpx.post(self.url + "/act", content=body, timeout=timeout)

    def session(self) -> str:
        """A new HTTP session's id."""
        reply = httpx.post(self.url + "/sessions")
        assert reply.status_code == 200, reply.text
        return reply.json()["session_id"]


class Gate:
    """Holds the model thread (a stuck GPU, say) until ``open``."""

    def __init__(self):
        self.executor = model_thread()
        self._event = threading.Event()

    def close(self):
        self._event.clear()
        self.executor.submit(self._event.wait)

    def open(self):
        self._event.set()


def actions(reply: httpx.Response) -> np.ndarray:
    assert reply.status_code == 200, reply.text
    return json_numpy.loads(reply.content)["actions"]
