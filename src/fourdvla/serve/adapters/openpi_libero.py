"""openpi's LIBERO example harness on the websocket, unmodified (``examples/libero/main.py`` with
``openpi_client.WebsocketClientPolicy``): ``prompt``, ``observation/image`` and
``observation/wrist_image`` (uint8, LIBERO's 256 x 256 render turned by 180 degrees and
``resize_with_pad``-ed to 224 x 224), ``observation/state`` (8 values: end-effector position and
axis-angle in the simulator's world frame, then the two finger positions); optional
``observation/image_depth`` and ``observation/wrist_image_depth`` (metres, laid out as their
images). The reply is ``{"actions": (chunk, 7)}`` in LIBERO's convention (world-frame controller
deltas, gripper -1 open / +1 closed).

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

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.calibration import Calibration, resized_intrinsics
from fourdvla.geometry import change_robot_frame
from fourdvla.serve.adapters.base import flags
from fourdvla.serve.adapters.native import Native

log = logging.getLogger(__name__)

# openpi LIBERO harness keys -> the model's views by position (primary, wrist).
OPENPI_IMAGES = ("observation/image", "observation/wrist_image")
OPENPI_DEPTHS = ("observation/image_depth", "observation/wrist_image_depth")
OPENPI_KEYS = {"prompt", "observation/state", *OPENPI_IMAGES, *OPENPI_DEPTHS, "reset", "observe"}
OPENPI_REPLAN_STEPS = 5  # the harness's default: it asserts each reply has at least this many
STEP_M = 0.02  # metres per control step at a full command, an upper bound (LIBERO: 1.25-1.3 cm)
COAST_M = 0.05  # metres the hand may coast after its commands stop (LIBERO: 1.5-4 cm)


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
            **flags(message),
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

    def new_episode(self, last, observation: dict) -> str | None:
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
