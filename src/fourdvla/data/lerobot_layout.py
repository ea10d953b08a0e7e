"""How a LeRobotDataset v3 maps onto the episode store (``LeRobotLayout``), and the cameras of the
episodes it gives: the dataset's video keys named as store cameras, its own action and state
columns with their units and rotation format stated, its depth where it has some, and the
calibration of a cameras file (the one ``fourdvla serve --cameras`` reads,
``fourdvla.calibration``).

Two layouts come with the project: ``DROID`` (LeRobot's port of DROID: its three cameras, the
actions rebuilt from the end-effector pose by the paper's preprocessing, ``fourdvla.data.
trajectory``) and ``LIBERO`` (the LIBERO datasets converted from OpenVLA's release, as openpi and
LeRobot publish them: ``observation.images.image`` and ``wrist_image``, the 7-D ``action`` in
LIBERO's controller units, ``observation.state``). Any other dataset is a layout of its own: in
Python, or a YAML file of these fields (``load_layout``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import yaml

from fourdvla.calibration import Calibration
from fourdvla.data.rgb_only import PLACEHOLDER_FOVY  # unused K: such a camera has no depth
from fourdvla.geometry import ROTATION_FORMATS, intrinsics_from_fov, resize_depth, resize_rgb

# The DROID cameras: store name -> the LeRobot video keys that may hold it (the first found).
DROID_CAMERAS = {
    "exterior_1": (
        "observation.images.exterior_1_left",
        "observation.images.exterior_image_1_left",
    ),
    "exterior_2": (
        "observation.images.exterior_2_left",
        "observation.images.exterior_image_2_left",
    ),
    "wrist": ("observation.images.wrist_left", "observation.images.wrist_image_left"),
}
FLIPS = {"": (), "horizontal": (2,), "vertical": (1,), "both": (1, 2)}  # axes of (T, H, W, ...)


@dataclass(frozen=True)
class LeRobotLayout:
    """What to read from a LeRobotDataset v3, and what it means.

    Attributes:
        cameras: {store camera name: video key}; empty: the DROID cameras found in info.json
            (``DROID_CAMERAS``).
        action: the dataset's (T, 7) action column, stored as it is but for the gripper
            (``gripper_range``); empty: actions rebuilt from ``ee_pose_key`` and
            ``gripper_key`` by the paper's preprocessing (DROID).
        action_units: what the action column's values are (the episodes' metadata).
        action_rotation: how its three rotation values are parametrised
            (``geometry.ROTATION_FORMATS``); the rebuilt actions are ``euler_xyz``.
        gripper_range: (open, closed): the action column's gripper values, mapped linearly to
            the project's 0 open .. 1 closed (LIBERO's: -1 open, +1 closed).
        state: the proprioception column (T, D), stored as ``proprio``; with the rebuilt actions
            the proprioception is the pose and the gripper.
        ee_pose_key: DROID's (6,) end-effector pose column (m, then extrinsic xyz Euler rad).
        gripper_key: DROID's (1,) gripper position column (0 open .. 1 closed).
        depth: {store camera name: depth feature}: a grayscale video (8- or 16-bit) or a
            (H, W) column; cameras without one have depth missing (RGB only).
        depth_unit_m: metres per stored depth unit (0.001: millimetres); 0 is missing.
        calibration: a cameras file (``fourdvla.calibration``): K and ``cam_to_base`` (or
            ``cam_to_ee``, posed from the proprioception) of the store cameras it names, for
            the images as stored (after ``image_flip``); empty: no camera is calibrated.
        image_flip: "", "horizontal", "vertical" or "both", applied to every frame (and depth
            map) read. OpenVLA's LIBERO release rotated the renders 180 degrees; the project's
            images are MuJoCo's render flipped vertically, so LIBERO's datasets need a
            horizontal flip to match what ``fourdvla.sim`` renders (``docs/conventions.md``).
        robot: the robot, for the metadata.
    """

    cameras: dict[str, str] = field(default_factory=dict)
    action: str = ""
    action_units: str = "metres and radians, base frame (x15 / x5 by droid_scale at training)"
    action_rotation: str = "euler_xyz"
    gripper_range: tuple[float, float] = (0.0, 1.0)
    state: str = ""
    ee_pose_key: str = "observation.state.cartesian_position"
    gripper_key: str = "observation.state.gripper_position"
    depth: dict[str, str] = field(default_factory=dict)
    depth_unit_m: float = 0.001
    calibration: str = ""
    image_flip: str = ""
    robot: str = "franka_panda"

    def __post_init__(self):
        object.__setattr__(self, "gripper_range", tuple(float(v) for v in self.gripper_range))
        object.__setattr__(self, "calibration", str(self.calibration or ""))
        if self.action_rotation not in ROTATION_FORMATS:
            raise ValueError(
                f"action_rotation: {self.action_rotation!r} is not one of {ROTATION_FORMATS}"
            )
        if len(self.gripper_range) != 2 or self.gripper_range[0] == self.gripper_range[1]:
            raise ValueError(f"gripper_range: (open, closed), two values, got {self.gripper_range}")
        if self.image_flip not in FLIPS:
            raise ValueError(f"image_flip: {self.image_flip!r} is not one of {list(FLIPS)}")
        if not self.depth_unit_m > 0:
            raise ValueError(f"depth_unit_m: must be > 0 metres, got {self.depth_unit_m}")
        if self.depth and not self.calibration:
            raise ValueError(
                "depth: lifting depth to 3D needs each camera's K and pose; give the cameras "
                "file (calibration)"
            )

    def video_keys(self, features: dict) -> dict[str, str]:
        """{store camera: video key} of a dataset with these info.json ``features``; ValueError
        naming what is missing."""
        videos = sorted(k for k, f in features.items() if f.get("dtype") == "video")
        if self.cameras:
            missing = sorted(set(self.cameras.values()) - set(videos))
            if missing:
                raise ValueError(f"cameras: {missing} are not video features (have {videos})")
            return dict(self.cameras)
        found = {
            name: next(k for k in keys if k in videos)
            for name, keys in DROID_CAMERAS.items()
            if any(k in videos for k in keys)
        }
        if not found:
            raise ValueError(f"no DROID camera among the video features {videos}")
        return found

    def check(self, features: dict, cameras: dict[str, str], calibration: Calibration | None):
        """ValueError, before any episode is read, for columns the dataset lacks, an action
        that is not 7 wide and depth on a camera the cameras file does not calibrate."""
        columns = [self.action, self.state] if self.action else [self.ee_pose_key]
        missing = [c for c in [*columns, *self.depth.values()] if c and c not in features]
        if missing:
            raise ValueError(f"features: the dataset has no {missing} (has {sorted(features)})")
        shape = features.get(self.action, {}).get("shape")
        if self.action and shape is not None and list(shape) != [7]:
            raise ValueError(f"action: {self.action!r} has shape {shape}; the project's is [7]")
        unknown = sorted(set(self.depth) - set(cameras))
        if unknown:
            raise ValueError(f"depth: {unknown} are not cameras of the layout {sorted(cameras)}")
        known = calibration.cameras if calibration is not None else {}
        strangers = sorted(set(known) - set(cameras))
        if strangers:  # a typo would leave a camera uncalibrated without a word
            raise ValueError(
                f"calibration: {strangers} in {self.calibration} are not cameras of the layout "
                f"{sorted(cameras)}"
            )
        uncalibrated = sorted(c for c in self.depth if c not in known)
        if uncalibrated:
            raise ValueError(f"depth: {uncalibrated} have no calibration in {self.calibration}")
        hand = sorted(c for c in cameras if c in known and known[c].eye_in_hand)
        if hand and self.action and not self.state:
            raise ValueError(
                f"state: the eye-in-hand cameras {hand} are posed from the end-effector pose in "
                "the state; name the state column"
            )

    def gripper(self, values: np.ndarray) -> np.ndarray:
        """The action column's gripper values -> 0 open .. 1 closed (clipped)."""
        open_, closed = self.gripper_range
        return np.clip((values - open_) / (closed - open_), 0.0, 1.0)

    def flip(self, frames: np.ndarray) -> np.ndarray:
        """``frames`` (T, H, W, ...) flipped as ``image_flip`` says."""
        axes = FLIPS[self.image_flip]
        return np.ascontiguousarray(np.flip(frames, axes)) if axes else frames


DROID = LeRobotLayout()
LIBERO = LeRobotLayout(
    cameras={
        "agentview": "observation.images.image",
        "robot0_eye_in_hand": "observation.images.wrist_image",
    },
    action="action",
    action_units="LIBERO OSC_POSE controller units",  # as fourdvla.data.libero records them
    action_rotation="rotvec",  # OSC_POSE's rotation delta is an axis-angle vector
    gripper_range=(-1.0, 1.0),
    state="observation.state",  # eef position (m), axis-angle (rad), the two finger joints
    image_flip="horizontal",
)
LAYOUTS = {"droid": DROID, "libero": LIBERO}


def load_layout(spec: str | Path) -> LeRobotLayout:
    """A layout by name (``LAYOUTS``), or a YAML file of ``LeRobotLayout`` fields over the
    layout its ``base`` names (default ``droid``). ValueError naming the file and the field."""
    if isinstance(spec, str) and spec in LAYOUTS:
        return LAYOUTS[spec]
    path = Path(spec)
    try:
        values = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(
            f"layout: {spec!r} is not one of {sorted(LAYOUTS)} nor a readable YAML "
            f"file ({' '.join(str(exc).split())})"
        ) from None
    if not isinstance(values, dict):
        raise ValueError(f"layout: {path} is not a mapping of layout fields")
    base = values.pop("base", "droid")
    known = {f.name for f in fields(LeRobotLayout)}
    unknown = sorted(set(values) - known)
    if base not in LAYOUTS or unknown:
        raise ValueError(
            f"layout: {path}: base {base!r} (one of {sorted(LAYOUTS)}), unknown fields {unknown} "
            f"(known: {sorted(known)})"
        )
    try:
        return replace(LAYOUTS[base], **values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"layout: {path}: {exc}") from None


def camera_arrays(
    frames: dict[str, np.ndarray],
    depths: dict[str, np.ndarray],
    calibration: Calibration | None,
    proprio: np.ndarray,
    image_size: tuple[int, int] | None,
) -> dict[str, dict[str, np.ndarray]]:
    """The episode's cameras from ``frames`` {camera: (T, H, W, 3) uint8} and ``depths``
    {camera: (T, H, W) metres}, resized to ``image_size`` (height, width; None: as they are).
    A calibrated camera gets its K scaled to the image and its pose, fixed or the end effector's
    from each step's ``proprio`` (T, >= 6) times ``cam_to_ee``; any other camera a placeholder K,
    the identity pose and no depth (never lifted to 3D)."""
    cameras = {}
    for name, rgb in frames.items():
        depth = depths.get(name)
        if image_size is not None:
            rgb = resize_rgb(rgb, tuple(image_size))
            depth = None if depth is None else resize_depth(depth, tuple(image_size))
        steps, height, width = rgb.shape[:3]
        known = calibration.cameras.get(name) if calibration is not None else None
        if known is None:
            K, poses = intrinsics_from_fov(height, width, PLACEHOLDER_FOVY), np.eye(4)[None]
        elif known.eye_in_hand:
            K = known.intrinsics((height, width), name)
            ee = [calibration.end_effector.pose(state) for state in proprio]
            poses = np.stack([known.pose(pose) for pose in ee])
        else:
            K, poses = known.intrinsics((height, width), name), known.cam_to_base[None]
        cameras[name] = {
            "rgb": np.ascontiguousarray(rgb, dtype=np.uint8),
            "depth": np.zeros((steps, height, width), np.float32) if depth is None else depth,
            "K": np.repeat(K[None], steps, axis=0),
            "cam_to_base": np.broadcast_to(poses, (steps, 4, 4)).copy(),
        }
    return cameras


def calibration_facts(layout: LeRobotLayout, calibration: Calibration | None, cameras) -> dict:
    """The metadata saying what the cameras hold: ``calibration`` ("none", or the file and each
    camera's kind) and ``depth`` ("missing", or each camera's feature)."""
    known = calibration.cameras if calibration is not None else {}
    kinds = {
        name: "none" if name not in known else "eye-in-hand" if known[name].eye_in_hand else "fixed"
        for name in cameras
    }
    facts = {"calibration": "none", "depth": "missing"}
    if calibration is not None:
        facts["calibration"] = {"file": str(Path(layout.calibration).resolve()), "cameras": kinds}
    if "none" in kinds.values():
        facts["placeholder_fovy_deg"] = math.degrees(PLACEHOLDER_FOVY)
    if layout.depth:
        facts["depth"] = {name: layout.depth.get(name, "missing") for name in cameras}
        facts["depth_unit_m"] = layout.depth_unit_m
    return facts
