"""OpenVLA's ``deploy.py`` on ``POST /act``: a json-numpy body ``{"image", "instruction",
"unnorm_key"}`` (or ``{"encoded": <that body as a json-numpy string>}``), answered with the bare
action array (for ``encoded``, as a json-numpy string)."""

from __future__ import annotations

import logging

import json_numpy

from fourdvla.calibration import Calibration
from fourdvla.serve import wire
from fourdvla.serve.adapters.base import flags
from fourdvla.serve.adapters.native import Native

log = logging.getLogger(__name__)

OPENVLA_KEYS = {"image", "instruction", "unnorm_key", "depth", "session_id", "reset", "observe"}


class OpenVLA(Native):
    """OpenVLA's REST convention on ``POST /act`` (see the module docstring)."""

    name = "openvla"

    def __init__(self, model, calibration: Calibration | None):
        super().__init__(model, calibration)
        if len(self.views) != 1:
            raise ValueError(
                f"adapter openvla: OpenVLA's clients send one image; the model has views "
                f"{list(self.views)}"
            )
        if self.calibration.missing(self.views):
            raise ValueError(
                f"adapter openvla: OpenVLA's clients send no calibration; --cameras must "
                f"calibrate {self.views[0]!r}"
            )
        self._unnorm_keys: set = set()

    def metadata(self) -> dict:
        return {**super().metadata(), "http": "OpenVLA deploy.py: POST /act, bare action array"}

    def http_observation(self, payload) -> dict:
        if isinstance(payload, dict) and "encoded" in payload:
            if len(payload) != 1 or not isinstance(payload["encoded"], str):
                raise ValueError("encoded: must be the only key, a json-numpy string")
            payload = wire.from_json(payload["encoded"])
        if not isinstance(payload, dict):
            raise ValueError("body must be a JSON object with image and instruction")
        if payload.get("reset") and "image" not in payload:
            return {"reset": True}
        unknown = sorted(str(k) for k in payload if k not in OPENVLA_KEYS)
        if unknown:
            raise ValueError(f"{unknown[0]}: not a key of OpenVLA's /act ({unknown})")
        if "image" not in payload:
            raise ValueError("image: missing")
        key = payload.get("unnorm_key")
        if key is not None and key not in self._unnorm_keys and len(self._unnorm_keys) < 16:
            self._unnorm_keys.add(key)
            log.info(
                "unnorm_key %r: ignored; the checkpoint carries one set of action statistics",
                key,
            )
        camera = {"rgb": payload["image"]}
        if "depth" in payload:
            camera["depth"] = payload["depth"]
        observation = {"instruction": payload.get("instruction"), **flags(payload)}
        return self.calibration.complete({**observation, "cameras": {self.views[0]: camera}})

    def http_body(self, payload, reply: dict) -> str:
        if "actions" not in reply:
            return json_numpy.dumps(reply)  # a reset or an observed frame: the native answer
        body = json_numpy.dumps(reply["actions"])
        return (
            json_numpy.dumps(body) if isinstance(payload, dict) and "encoded" in payload else body
        )
