"""The peer protocols a server speaks (``fourdvla serve --adapter``), one module per peer, all
behind ``Adapter``: how a request becomes the project's observation, how a reply leaves, when a
request starts a new episode.

- ``native`` (the default, ``adapters.native``): the project's contract on the websocket
  (openpi's framing) and on ``POST /act``; a calibration file (``--cameras``) fills in what a
  request leaves out.
- ``openpi-libero`` (``adapters.openpi_libero``): openpi's LIBERO example harness, unmodified.
- ``openvla`` (``adapters.openvla``): OpenVLA's ``deploy.py`` client on ``POST /act``.

A new peer is one module here with an ``Adapter`` subclass (most start from ``Native``) and its
entry in ``ADAPTERS`` (``docs/extending.md``).
"""

from __future__ import annotations

import abc

import numpy as np


class Adapter(abc.ABC):
    """One peer protocol for one model (its views and calibration)."""

    name: str

    @abc.abstractmethod
    def metadata(self) -> dict:
        """What the server's metadata says of the protocol."""

    @abc.abstractmethod
    def websocket_observation(self, message) -> dict:
        """A decoded websocket message -> the contract observation (``{"reset": True}`` for a
        reset alone); ValueError for a request the protocol does not allow. Runs off the event
        loop."""

    @abc.abstractmethod
    def http_observation(self, payload) -> dict:
        """A ``POST /act`` body -> the contract observation, as ``websocket_observation``."""

    @abc.abstractmethod
    def reply(self, actions: np.ndarray, timing: dict, notes: dict) -> dict:
        """The step's reply in the protocol's convention (``actions`` in the project's)."""

    @abc.abstractmethod
    def http_body(self, payload, reply: dict) -> str:
        """The HTTP body of ``reply`` to ``payload``."""

    @abc.abstractmethod
    def new_episode(self, last, observation: dict) -> str | None:
        """Why ``observation`` starts a new episode without a reset, after the session's
        ``last`` step (a ``streams.Step`` or None); None: it does not."""


def flags(payload: dict) -> dict:
    """The contract's ``reset`` / ``observe`` flags a request carries."""
    return {k: payload[k] for k in ("reset", "observe") if payload.get(k)}
