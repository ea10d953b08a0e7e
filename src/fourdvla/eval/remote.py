"""Evaluation with the model in a policy server (``fourdvla eval libero --server ws://host:port``):
the simulator runs here, the model in ``fourdvla serve`` elsewhere (a GPU box).

``RemotePolicy`` is ``FourDVLAPolicy.act`` over the websocket: a prediction every ``execute``
steps, and in between each frame joins the server's history (``observe``), so the server's
session sees the frames and predicts the actions the in-process policy would. Each evaluation
worker holds one connection, one episode at a time (reset at each episode's start). What the
server runs comes from its metadata: its views, its chunk, and its checkpoint and weights' hash
for ``eval_info.json`` (a server that does not name its weights is refused: a report must say
what it evaluated).
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass

import numpy as np

from fourdvla.client import PolicyClient
from fourdvla.policy import check_execute


@dataclass(frozen=True)
class ServedModel:
    """What a policy server says it runs."""

    views: tuple[str, ...]
    chunk: int
    checkpoint: str
    checkpoint_sha256: str
    needs_every_frame: bool = True


@functools.cache  # one look per process: the report and the settings both ask
def served_model(uri: str, api_key: str | None = None) -> ServedModel:
    """The model behind the server at ``uri``, from its metadata; ValueError for a server this
    evaluation cannot use. ``api_key``: the server's (default $FOURDVLA_API_KEY)."""
    with PolicyClient(uri, port=None, api_key=api_key, retries=3, timeout=60) as client:
        meta = client.metadata
    if meta.get("server") != "fourdvla" or meta.get("adapter", "native") != "native":
        raise ValueError(
            f"server: {uri} is not a fourdvla server on its native protocol "
            f"(server {meta.get('server')!r}, adapter {meta.get('adapter')!r})"
        )
    if not meta.get("checkpoint_sha256"):
        raise ValueError(f"server: {uri} does not name its checkpoint's weights (sha256)")
    shape = meta["action_shape"]
    return ServedModel(
        tuple(meta["views"]),
        shape[0] if len(shape) == 2 else 1,
        meta["checkpoint"],
        meta["checkpoint_sha256"],
        meta.get("needs_every_frame", True),  # a server that does not say: send every frame
    )


class ClientPolicy:
    """``FourDVLAPolicy``'s ``reset`` and ``act`` with the model elsewhere, behind ``client``
    (``infer``, ``observe``, ``reset`` and ``close`` of one session: a policy server's, or the
    evaluation's own model host, ``fourdvla.eval.batched``), for a model predicting ``chunk``
    actions that reads the frames between predictions where ``needs_every_frame``."""

    def __init__(self, client, chunk: int, needs_every_frame: bool, execute: int = 1):
        self.client = client
        self.execute = check_execute(execute, chunk)
        self.needs_every_frame = needs_every_frame
        self._queue: deque[np.ndarray] = deque()

    def reset(self) -> None:
        self.client.reset()
        self._queue.clear()

    def wants_observation(self) -> bool:
        """As ``FourDVLAPolicy.wants_observation``, by the model's word."""
        return not self._queue or self.needs_every_frame

    def act(self, observation: dict | None) -> np.ndarray:
        """One observation -> the (7,) action to execute now (chunks as ``FourDVLAPolicy.act``
        executes them: the frames in between only join the history, and are not sent where
        the model reads none)."""
        if self._queue:
            if self.needs_every_frame:
                self.client.observe(observation)
        else:
            actions = np.asarray(self.client.infer(observation)["actions"])
            self._queue.extend(actions[: self.execute] if actions.ndim == 2 else [actions])
        return self._queue.popleft()

    def close(self) -> None:
        self.client.close()


class RemotePolicy(ClientPolicy):
    """``FourDVLAPolicy``'s ``reset`` and ``act`` with the model in a server."""

    def __init__(
        self, uri: str, execute: int = 1, timeout: float | None = 120.0, api_key: str | None = None
    ):
        served = served_model(uri, api_key)
        client = PolicyClient(uri, port=None, api_key=api_key, timeout=timeout)
        super().__init__(client, served.chunk, served.needs_every_frame, execute)
