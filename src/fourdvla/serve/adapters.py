"""What a client sends and expects back, per protocol (``fourdvla serve --adapter``), and each
session's episodes as the server keeps them (``Stream``).

- ``native`` (the default): the project's contract on the websocket (openpi's framing) and on
  ``POST /act``; a calibration file (``--cameras``) fills in what a request leaves out.
- ``openpi-libero``: the websocket speaks openpi's LIBERO example harness
  (``examples/libero/main.py`` with ``openpi_client.WebsocketClientPolicy``), unmodified:
  ``prompt``, ``observation/image`` and ``observation/wrist_image`` (uint8, LIBERO's 256 x 256
  render turned by 180 degrees and ``resize_with_pad``-ed to 224 x 224), ``observation/state``
  (8 values: end-effector position and axis-angle in the simulator's world frame, then the two
  finger positions); optional ``observation/image_depth`` and ``observation/wrist_image_depth``
  (metres, laid out as their images). The reply is ``{"actions": (chunk, 7)}`` in LIBERO's
  convention (world-frame controller deltas, gripper -1 open / +1 closed).
- ``openvla``: ``POST /act`` speaks OpenVLA's ``deploy.py``: a json-numpy body ``{"image",
  "instruction", "unnorm_key"}`` (or ``{"encoded": <that body as a json-numpy string>}``),
  answered with the bare action array (for ``encoded``, as a json-numpy string).

Why the openpi images are mirrored back: MuJoCo renders bottom-up and robosuite hands the image
over as rendered, so the harness's 180-degree turn of it is the upright view mirrored left-right,
which no pinhole K and rigid pose describe. The project's data and the calibration file hold the
upright view (``fourdvla.sim``'s vertical flip), so the adapter reverses the columns (lossless)
and computes K for the 224 x 224 image from the calibrated one: scaled to the resized part and
shifted by the padding (after the mirror, the right padding is on the left).

New episodes on openpi's harness, which never resets and keeps one connection for every episode:
a request starts a new episode when it is ``{"reset": True}`` (the exact way), when its prompt
differs from the previous request's (a new task), or when the end effector is farther from where
the previous request saw it than the actions of the last reply could have moved it (the harness
reset the scene): ``COAST_M + STEP_M * sum ||clip(a_xyz, -1, 1)||`` over the reply's actions.
LIBERO's controller moves the hand about 1.25-1.3 cm per step at a full command and coasts
1.5-4 cm after it; ``STEP_M`` and ``COAST_M`` bound both. An episode that ends within that
distance of the next one's start is not told apart: send ``{"reset": True}`` or connect anew.
The harness sends only the frames at which it asks for actions (every ``replan_steps``), so
those, and no frames in between, make up the history.
"""

from __future__ import annotations

import logging
import time
import weakref
from dataclasses import dataclass

import json_numpy
import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.calibration import Calibration, resized_intrinsics
from fourdvla.geometry import change_robot_frame, valid_depth
from fourdvla.policy import NonFiniteAction, check_actions
from fourdvla.serve import wire

ADAPTERS = ("native", "openpi-libero", "openvla")
log = logging.getLogger(__name__)

# openpi LIBERO harness keys -> the model's views by position (primary, wrist).
OPENPI_IMAGES = ("observation/image", "observation/wrist_image")
OPENPI_DEPTHS = ("observation/image_depth", "observation/wrist_image_depth")
OPENPI_KEYS = {"prompt", "observation/state", *OPENPI_IMAGES, *OPENPI_DEPTHS, "reset", "observe"}
OPENPI_REPLAN_STEPS = 5  # the harness's default: it asserts each reply has at least this many
STEP_M = 0.02  # metres per control step at a full command, an upper bound (LIBERO: 1.25-1.3 cm)
COAST_M = 0.05  # metres the hand may coast after its commands stop (LIBERO: 1.5-4 cm)
OPENVLA_KEYS = {"image", "instruction", "unnorm_key", "depth", "session_id", "reset", "observe"}


def _flags(payload: dict) -> dict:
    return {k: payload[k] for k in ("reset", "observe") if payload.get(k)}


class Native:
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
            observation = {"instruction": payload.get("instruction"), **_flags(payload)}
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

    def new_episode(self, last: Step | None, observation: dict) -> str | None:
        """Why ``observation`` starts a new episode without a reset (None: it does not)."""
        return None


class OpenpiLibero(Native):
    """openpi's LIBERO example harness on the websocket (see the module docstring)."""

    name = "openpi-libero"

    def __init__(self, model, calibration: Calibration | None):
        super().__init__(model, calibration)
        cfg = model.config
        if len(self.views) > len(OPENPI_IMAGES):
            raise ValueError(
                f"adapter openpi-libero: the harness sends {len(OPENPI_IMAGES)} images; the "
                f"model has views {list(self.views)}"
            )
        missing = self.calibration.missing(self.views)
        if missing:
            raise ValueError(
                f"adapter openpi-libero: the harness sends no calibration; --cameras must "
                f"calibrate every view of the model, missing {missing}"
            )
        if cfg.proprio:
            # openpi's state gives robosuite's hand body orientation, not the grip site's that
            # the project's LIBERO proprioception holds: a proprio model would read it wrongly.
            raise ValueError(
                "adapter openpi-libero: this model reads the proprioceptive state, whose "
                "orientation the harness reports in another frame than the project's data"
            )
        self.chunk = cfg.chunk
        if cfg.chunk < OPENPI_REPLAN_STEPS:
            log.warning(
                "adapter openpi-libero: the model predicts %d action(s) per request; openpi's "
                "LIBERO harness asserts at least its replan_steps (default %d): run it with "
                "--args.replan-steps %d or fewer",
                cfg.chunk,
                OPENPI_REPLAN_STEPS,
                cfg.chunk,
            )

    def metadata(self) -> dict:
        return {
            **super().metadata(),
            "protocol": "openpi LIBERO example harness (msgpack-numpy)",
            "action": "LIBERO: world-frame OSC_POSE deltas, gripper -1 open / +1 closed",
            "action_shape": [self.chunk, 7],
            "episodes": "{'reset': True}, a new prompt, or an end-effector jump starts one",
        }

    def websocket_observation(self, message):
        if not isinstance(message, dict):
            raise ValueError("message: must be a map of openpi's LIBERO keys")
        if message.get("reset") and OPENPI_IMAGES[0] not in message:
            return {"reset": True}
        unknown = sorted(str(k) for k in message if k not in OPENPI_KEYS)
        if unknown:
            raise ValueError(f"{unknown[0]}: not a key of openpi's LIBERO harness ({unknown})")
        prompt = message.get("prompt")
        if not isinstance(prompt, str):
            raise ValueError("prompt: missing or not a string (the instruction)")
        state = message.get("observation/state")
        values = np.asarray(state, dtype=np.float64) if isinstance(state, np.ndarray) else None
        if values is None or values.shape != (8,) or not np.isfinite(values).all():
            raise ValueError(
                "observation/state: must be 8 finite values (end-effector position, axis-angle, "
                "two finger positions)"
            )
        ee_pose = self.calibration.end_effector.pose(values[:6], rotation="rotvec")
        euler = Rotation.from_matrix(ee_pose[:3, :3]).as_euler("xyz")
        cameras = {}
        for view, image_key, depth_key in zip(
            self.views, OPENPI_IMAGES, OPENPI_DEPTHS, strict=False
        ):
            cameras[view] = self._camera(view, message, image_key, depth_key)
        observation = {
            "instruction": prompt,
            "cameras": cameras,
            "state": np.concatenate([ee_pose[:3, 3], euler, values[6:8]]).astype(np.float32),
            **_flags(message),
        }
        return self.calibration.complete(observation, ee_pose=ee_pose)

    def _camera(self, view: str, message: dict, image_key: str, depth_key: str) -> dict:
        image = message.get(image_key)
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{image_key}: missing or not an (H, W, 3) image")
        camera = {"rgb": np.ascontiguousarray(image[:, ::-1])}
        height, width = image.shape[:2]
        calibrated = self.calibration.cameras[view]
        h0, w0 = calibrated.image_size
        # openpi_client.image_tools.resize_with_pad: fit inside, keep the aspect, centre.
        ratio = max(w0 / width, h0 / height)
        rh, rw = int(h0 / ratio), int(w0 / ratio)
        top, left = max(0, int((height - rh) / 2)), max(0, int((width - rw) / 2))
        camera["K"] = resized_intrinsics(calibrated.K, (h0, w0), (rh, rw), (width - left - rw, top))
        if depth_key in message:
            depth = message[depth_key]
            if isinstance(depth, np.ndarray) and depth.ndim == 3 and depth.shape[2] == 1:
                depth = depth[..., 0]
            if not isinstance(depth, np.ndarray) or depth.ndim != 2:
                raise ValueError(f"{depth_key}: must be an (H, W) depth image in metres")
            camera["depth"] = np.ascontiguousarray(depth[:, ::-1])
        return camera

    def reply(self, actions: np.ndarray, timing: dict, notes: dict) -> dict:
        chunk = actions if actions.ndim == 2 else actions[None]
        # Base-frame deltas -> the state's (world) frame: LIBERO's rotation deltas are
        # rotation vectors, which turn with the frame.
        to_world = Rotation.from_matrix(self.calibration.end_effector.state_to_base[:3, :3].T)
        world = change_robot_frame(to_world, np.zeros(3), action=chunk, action_rotation="rotvec")
        libero = world.action
        libero[:, 6] = np.where(chunk[:, 6] > 0.5, 1.0, -1.0)
        return {"actions": libero, "server_timing": timing, **notes}

    def new_episode(self, last: Step | None, observation: dict) -> str | None:
        if last is None or "cameras" not in observation:
            return None
        if observation["instruction"] != last.instruction:
            return "the prompt changed"
        moved = float(np.linalg.norm(observation["state"][:3] - last.position))
        commands = np.clip(np.atleast_2d(last.actions)[:, :3], -1.0, 1.0)
        reach = COAST_M + STEP_M * float(np.linalg.norm(commands, axis=1).sum())
        if moved > reach:
            return f"the end effector moved {moved:.3f} m, its commands reach {reach:.3f} m"
        return None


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
        observation = {"instruction": payload.get("instruction"), **_flags(payload)}
        return self.calibration.complete({**observation, "cameras": {self.views[0]: camera}})

    def http_body(self, payload, reply: dict) -> str:
        if "actions" not in reply:
            return json_numpy.dumps(reply)  # a reset or an observed frame: the native answer
        body = json_numpy.dumps(reply["actions"])
        return (
            json_numpy.dumps(body) if isinstance(payload, dict) and "encoded" in payload else body
        )


def make_adapter(name: str, model, calibration: Calibration | None = None) -> Native:
    """The adapter ``name`` (one of ``ADAPTERS``) for ``model``; ValueError if it cannot serve
    this model with this calibration."""
    kinds = {"native": Native, "openpi-libero": OpenpiLibero, "openvla": OpenVLA}
    if name not in kinds:
        raise ValueError(f"adapter: {name!r} is not one of {ADAPTERS}")
    return kinds[name](model, calibration)


@dataclass(frozen=True)
class Step:
    """What the adapter remembers of a session's last step."""

    instruction: str
    position: np.ndarray  # end-effector position (state[:3]), when the state has one
    actions: np.ndarray  # the reply, in the project's convention


class Stream:
    """One websocket connection's or HTTP session's episodes: when a new one starts, what was
    logged already, and the recording (``fourdvla.serve.record``). It holds no policy (the
    caller passes it), so an HTTP session's stream dies with its policy."""

    def __init__(self, adapter: Native, recording=None, name: str = "session"):
        self.adapter, self.recording, self.name = adapter, recording, name
        self.last: Step | None = None
        self.noted: set[str] = set()

    def reset(self, policy, why: str) -> None:
        policy.reset()
        self.last = None
        if self.recording is not None:
            self.recording.cut(why)

    async def answer(self, policy, observation: dict, batcher, anonymous: bool = False) -> dict:
        """The reply to one admitted observation: a reset, an observed frame or a step."""
        why = (
            "reset"
            if observation.get("reset")
            else self.adapter.new_episode(self.last, observation)
        )
        if why is not None:
            if why != "reset":
                log.info("%s: a new episode (%s)", self.name, why)
            self.reset(policy, why)
            if "cameras" not in observation:
                return {"reset": True}
        if observation.get("observe"):
            timing = await batcher.observe(policy, observation, anonymous=anonymous)
            if self.recording is not None:
                self.recording.add(observation, None, time.monotonic())
            return {"observed": True, "server_timing": timing}
        actions, timing = await batcher.step(policy, observation, anonymous=anonymous)
        reply = self.adapter.reply(actions, timing, self._notes(observation))
        try:  # the policy checked its actions; these are the ones that leave, in the protocol's
            check_actions(np.asarray(reply["actions"], dtype=np.float64))
        except NonFiniteAction:
            policy.discard()
            raise
        if self.recording is not None:
            self.recording.add(observation, actions, time.monotonic())
        state = np.asarray(observation.get("state", np.zeros(3)), dtype=np.float64)
        self.last = Step(observation["instruction"], state[:3], actions)
        return reply

    def _notes(self, observation: dict) -> dict:
        """``missing_depth``: the model's views with no valid depth pixel in this request (the
        spatial embedding is skipped there), logged once per session."""
        if not self.adapter.spatial:
            return {}
        cameras = observation["cameras"]
        missing = [
            v for v in self.adapter.views if not valid_depth(np.asarray(cameras[v]["depth"])).any()
        ]
        if missing and "depth" not in self.noted:
            self.noted.add("depth")
            log.warning(
                "%s: cameras %s send no depth: the spatial embedding is skipped for them, and a "
                "model trained with depth runs off its training inputs",
                self.name,
                missing,
            )
        return {"missing_depth": missing} if missing else {}

    def close(self) -> None:
        if self.recording is not None:
            self.recording.cut("closed")


class HttpStreams:
    """The stream of each HTTP session, kept as long as the session's policy lives (an evicted
    session's recording is written when its policy goes)."""

    def __init__(self, adapter: Native, recorder=None):
        self.adapter, self.recorder = adapter, recorder
        self._streams: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def of(self, policy) -> Stream:
        stream = self._streams.get(policy)
        if stream is None:
            recording = self.recorder and self.recorder.recording("http", self.adapter.views)
            stream = self._streams[policy] = Stream(self.adapter, recording, "HTTP session")
            weakref.finalize(policy, stream.close)
        return stream
