"""The peer protocols a server speaks (``fourdvla serve --adapter``): ``Adapter`` and one module
per peer (``base``, ``native``, ``openpi_libero``, ``openvla``); ``ADAPTERS`` names them."""

from __future__ import annotations

from fourdvla.calibration import Calibration
from fourdvla.serve.adapters.base import Adapter
from fourdvla.serve.adapters.native import Native
from fourdvla.serve.adapters.openpi_libero import OpenpiLibero
from fourdvla.serve.adapters.openvla import OpenVLA

ADAPTERS: dict[str, type[Adapter]] = {
    "native": Native,
    "openpi-libero": OpenpiLibero,
    "openvla": OpenVLA,
}

__all__ = ["ADAPTERS", "Adapter", "Native", "OpenVLA", "OpenpiLibero", "make_adapter"]


def make_adapter(name: str, model, calibration: Calibration | None = None) -> Adapter:
    """The adapter ``name`` (one of ``ADAPTERS``) for ``model``; ValueError if it cannot serve
    this model with this calibration."""
    if name not in ADAPTERS:
        raise ValueError(f"adapter: {name!r} is not one of {tuple(ADAPTERS)}")
    return ADAPTERS[name](model, calibration)
