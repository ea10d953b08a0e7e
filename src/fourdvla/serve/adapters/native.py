"""The project's own protocol on the websocket and on ``POST /act``."""

from __future__ import annotations

import json_numpy
import numpy as np

from fourdvla.calibration import Calibration
from fourdvla.serve.adapters.base import Adapter, flags


class Native(Adapter):
    """The project's own protocol; ``calibration`` fills in K, cam_to_base and depth."""

    name = "native"

    def __init__(self, model, calibration: Calibration | None = None):
        self.views = tuple(model.config.views)
        self.spatial = model.config.spatial
        self.calibration = calibration or Calibration()
        self.calibration.check_views(self.views)

    def metadata(self) -> dict:
        return {
            "adapter": self.name,
            "calibrated_cameras": {
                name: "eye-in-hand" if c.eye_in_hand else "fixed"
                for name, c in self.calibration.cameras.items()
            },
        }

    def websocket_observation(self, message):
        """A decoded websocket message -> the contract observation (runs off the event loop)."""
        return self.calibration.complete(message)

    def http_observation(self, payload) -> dict:
        """A /act body -> the contract observation (``{"reset": True}`` for a reset on its own):
        the contract's form (``instruction`` + ``cameras``) or, for a one-view model, OpenVLA's
        flat one (``image`` plus ``depth``, ``K``, ``cam_to_base`` and ``instruction``)."""
        if not isinstance(payload, dict):
            raise ValueError("body must be a JSON object")
        if "cameras" in payload:
            keys = ("instruction", "cameras", "state", "reset", "observe")
            return self.calibration.complete({k: payload[k] for k in keys if k in payload})
        if "image" in payload:
            if len(self.views) != 1:
                raise ValueError(
                    f"image: this model needs cameras {list(self.views)}; send 'cameras'"
                )
            camera = {"rgb": payload["image"]}
            for key in ("depth", "K", "cam_to_base"):
                if key in payload:
                    camera[key] = payload[key]
            observation = {"instruction": payload.get("instruction"), **flags(payload)}
            if "state" in payload:
                observation["state"] = payload["state"]
            return self.calibration.complete({**observation, "cameras": {self.views[0]: camera}})
        if payload.get("reset"):
            return {"reset": True}
        raise ValueError(
            "body: needs 'cameras' (or 'image' for a one-view model) and 'instruction'"
        )

    def reply(self, actions: np.ndarray, timing: dict, notes: dict) -> dict:
        return {"actions": actions, "server_timing": timing, **notes}

    def http_body(self, payload, reply: dict) -> str:
        return json_numpy.dumps(reply)

    def new_episode(self, last, observation: dict) -> str | None:
        """Why ``observation`` starts a new episode without a reset (None: it does not)."""
        return None
