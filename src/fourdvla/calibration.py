"""Camera calibration as deploy-time configuration (``fourdvla serve --cameras cams.yaml``,
``fourdvla calib check``): a robot cell's fixed, calibrated cameras, so that a request need not
send K and ``cam_to_base`` with every image.

The file is YAML (or JSON, which YAML reads too)::

    cameras:
      agentview:                  # a view of the model
        image_size: [480, 640]    # height, width in pixels of the image K is for
        K: [[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]]
        cam_to_base: [[...], [...], [...], [0, 0, 0, 1]]   # fixed camera -> robot base
      wrist:
        image_size: [480, 640]
        K: [[...], [...], [0, 0, 1]]
        cam_to_ee: [[...], [...], [...], [0, 0, 0, 1]]     # eye-in-hand: camera -> end effector
    end_effector:                 # how `state` gives the end-effector pose (eye-in-hand only)
      rotation: euler_xyz         # the 3 values after the position: euler_xyz (default), rotvec
      state_to_base: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]

Frames and units are ``docs/conventions.md``'s: metres, OpenCV camera axes, K in pixels of an
image of ``image_size`` (pixel centres at u + 0.5), ``cam_to_base`` taking camera points to the
robot base frame. An eye-in-hand camera's pose at each step is ``ee_pose @ cam_to_ee`` (the
hand-eye transform), with ``ee_pose`` the end-effector pose read from the step's ``state``: its
first three values are the position in metres, the next three the orientation (extrinsic xyz
Euler angles in radians by default, the layout of the project's LIBERO and DROID proprioception;
``rotvec`` for an axis-angle vector), both in the frame ``state_to_base`` takes to the robot
base (the identity by default: the state is in the base frame).

K is scaled with the image that arrives (``resized_intrinsics``); an image of another
aspect ratio is refused, since it was cropped or padded and no scaling makes K right for it.
Everything is checked when the file is read (``observation.validate_calibration``: finite,
pinhole with positive focal lengths, rigid), and errors name the camera and the field.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fourdvla.geometry import ROTATION_FORMATS, rigidity_error, rotation_from
from fourdvla.observation import RIGID_TOLERANCE, validate_calibration

CAMERA_KEYS = ("image_size", "K", "cam_to_base", "cam_to_ee")
END_EFFECTOR_KEYS = ("rotation", "state_to_base")
ASPECT_TOLERANCE = 0.01  # relative: rounding a resize to whole pixels changes it a little


def resized_intrinsics(K, src_hw, dst_hw, shift=(0.0, 0.0)) -> np.ndarray:
    """``geometry.resize_intrinsics`` from ``src_hw`` to ``dst_hw`` (height, width), then the
    principal point moved by ``shift`` = (du, dv) pixels (``crop_intrinsics`` of a negative
    corner: padding), in numpy. It runs on the server's admission threads, where torch ops (the
    geometry module's) cost a loaded machine ~13 ms a request beside the model's thread
    (``benchmarks/serve_load.py --adapters``: openpi-libero's overhead fell to the native
    protocol's without them)."""
    K = np.array(K, dtype=np.float64)
    K[0] *= dst_hw[1] / src_hw[1]
    K[1] *= dst_hw[0] / src_hw[0]
    K[0, 2] += shift[0]
    K[1, 2] += shift[1]
    return K


@dataclass(frozen=True)
class EndEffector:
    """How a step's ``state`` gives the end-effector pose: ``state[:3]`` the position (m),
    ``state[3:6]`` the orientation in ``rotation`` (``geometry.ROTATION_FORMATS``), both in the
    frame that ``state_to_base`` (4, 4) takes to the robot base frame."""

    rotation: str = "euler_xyz"
    state_to_base: np.ndarray = field(default_factory=lambda: np.eye(4))

    def pose(self, state, rotation: str | None = None) -> np.ndarray:
        """(4, 4) end-effector pose in the robot base frame; ``rotation`` overrides the file's
        (a protocol whose state has a fixed layout). ValueError for a state without a pose."""
        values = np.asarray(state, dtype=np.float64) if state is not None else None
        if values is None or values.ndim != 1 or len(values) < 6 or not np.isfinite(values).all():
            raise ValueError(
                "state: an eye-in-hand camera's pose comes from the end-effector pose in state "
                "(position in metres, then 3 rotation values); send at least 6 finite values"
            )
        pose = np.eye(4)
        pose[:3, :3] = rotation_from(values[3:6], rotation or self.rotation).as_matrix()
        pose[:3, 3] = values[:3]
        return self.state_to_base @ pose


@dataclass(frozen=True)
class CameraCalibration:
    """One camera: K (3, 3) for an image of ``image_size`` (height, width) pixels, and either
    ``cam_to_base`` (4, 4, a fixed camera) or ``cam_to_ee`` (4, 4, eye-in-hand)."""

    image_size: tuple[int, int]
    K: np.ndarray
    cam_to_base: np.ndarray | None = None
    cam_to_ee: np.ndarray | None = None

    @property
    def eye_in_hand(self) -> bool:
        return self.cam_to_ee is not None

    def intrinsics(self, size: tuple[int, int], name: str) -> np.ndarray:
        """K for an image of ``size`` (height, width): scaled from ``image_size``."""
        (height, width), (h0, w0) = size, self.image_size
        if abs(width / height - w0 / h0) > ASPECT_TOLERANCE * (w0 / h0):
            raise ValueError(
                f"cameras[{name!r}]: a {height}x{width} image does not have the aspect ratio of "
                f"the calibrated {h0}x{w0}, so K cannot be scaled to it (cropped or padded?); "
                "send its K"
            )
        return resized_intrinsics(self.K, self.image_size, (height, width))

    def pose(self, ee_pose: np.ndarray | None) -> np.ndarray:
        """cam_to_base (4, 4): the fixed pose, or ``ee_pose @ cam_to_ee``."""
        return self.cam_to_base if self.cam_to_ee is None else ee_pose @ self.cam_to_ee


@dataclass(frozen=True)
class Calibration:
    """A cell's cameras by name (empty: nothing to fill in but depth) and its end effector."""

    cameras: dict[str, CameraCalibration] = field(default_factory=dict)
    end_effector: EndEffector = field(default_factory=EndEffector)

    def complete(self, observation, ee_pose: np.ndarray | None = None):
        """``observation`` (a contract dict, possibly incomplete) with what it lacks filled in:
        K and cam_to_base of each calibrated camera (what the request sends wins) and, for any
        camera, a depth of zeros (all missing: the spatial embedding is skipped there) when it
        sends none. ``ee_pose`` (4, 4, base frame) replaces reading the pose from ``state``.
        Anything malformed is left as it is, for the contract check to name."""
        if not isinstance(observation, dict) or not isinstance(observation.get("cameras"), dict):
            return observation
        cameras = {}
        for name, camera in observation["cameras"].items():
            rgb = camera.get("rgb") if isinstance(camera, dict) else None
            if not isinstance(rgb, np.ndarray) or rgb.ndim != 3:
                cameras[name] = camera
                continue
            camera = dict(camera)
            size = rgb.shape[:2]
            if "depth" not in camera:
                camera["depth"] = np.zeros(size, dtype=np.float32)
            calibration = self.cameras.get(name)
            if calibration is not None:
                if "K" not in camera:
                    camera["K"] = calibration.intrinsics(size, name)
                if "cam_to_base" not in camera:
                    if calibration.eye_in_hand and ee_pose is None:
                        ee_pose = self.end_effector.pose(observation.get("state"))
                    camera["cam_to_base"] = calibration.pose(ee_pose)
            cameras[name] = camera
        return {**observation, "cameras": cameras}

    def check_views(self, views: Iterable[str]) -> None:
        """ValueError for a camera that is not one of ``views`` (the model's): a typo would
        otherwise leave that view uncalibrated without a word."""
        views = list(views)
        for name in self.cameras:
            if name not in views:
                raise ValueError(f"cameras.{name}: not a view of the model (its views: {views})")

    def missing(self, views: Iterable[str]) -> list[str]:
        """The views that have no calibration here."""
        return [v for v in views if v not in self.cameras]


def load_calibration(path: str | Path, views: Iterable[str] | None = None) -> Calibration:
    """Read and check a calibration file; ``views`` (the model's) refuses cameras it lacks.

    Raises:
        ValueError: naming the file, the camera and the field.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cameras: cannot read {path} ({exc.strerror})") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml  # the serve extra (pyyaml)

            data = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - any parse error is a bad file
        raise ValueError(f"{path}: not valid {path.suffix.lstrip('.') or 'YAML'} ({exc})") from None
    try:
        return parse_calibration(data, views)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def parse_calibration(data, views: Iterable[str] | None = None) -> Calibration:
    """A calibration from the file's parsed content (see the module docstring)."""
    if not isinstance(data, dict):
        raise ValueError("must be a mapping with 'cameras' (and optionally 'end_effector')")
    _known_keys(data, ("cameras", "end_effector"), "the file")
    cameras = data.get("cameras")
    if not isinstance(cameras, dict) or not cameras:
        raise ValueError("cameras: must map camera names to their calibration")
    parsed = {str(name): _camera(str(name), entry) for name, entry in cameras.items()}
    calibration = Calibration(parsed, _end_effector(data.get("end_effector") or {}))
    if views is not None:
        calibration.check_views(views)
    return calibration


def _known_keys(entry: dict, known: tuple[str, ...], where: str) -> None:
    unknown = sorted(str(k) for k in entry if k not in known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown} (known: {list(known)})")


def _camera(name: str, entry) -> CameraCalibration:
    where = f"cameras.{name}"
    if not isinstance(entry, dict):
        raise ValueError(
            f"{where}: must be a mapping with image_size, K and cam_to_base or cam_to_ee"
        )
    _known_keys(entry, CAMERA_KEYS, where)
    size = entry.get("image_size")
    if (
        not isinstance(size, (list, tuple))
        or len(size) != 2
        or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in size)
    ):
        raise ValueError(
            f"{where}.image_size: must be [height, width], positive whole pixels, got {size!r}"
        )
    if "K" not in entry:
        raise ValueError(f"{where}.K: missing")
    poses = [key for key in ("cam_to_base", "cam_to_ee") if key in entry]
    if len(poses) != 1:
        raise ValueError(
            f"{where}: give exactly one of cam_to_base (a fixed camera) and cam_to_ee (an "
            f"eye-in-hand camera), got {poses or 'neither'}"
        )
    K, pose = validate_calibration(
        entry["K"], entry[poses[0]], (f"{where}.K", f"{where}.{poses[0]}")
    )
    return CameraCalibration(tuple(size), K, **{poses[0]: pose})


def _end_effector(entry) -> EndEffector:
    if not isinstance(entry, dict):
        raise ValueError("end_effector: must be a mapping with rotation and state_to_base")
    _known_keys(entry, END_EFFECTOR_KEYS, "end_effector")
    rotation = entry.get("rotation", "euler_xyz")
    if rotation not in ROTATION_FORMATS:
        raise ValueError(f"end_effector.rotation: {rotation!r} is not one of {ROTATION_FORMATS}")
    pose = np.eye(4)
    if "state_to_base" in entry:
        try:
            pose = np.asarray(entry["state_to_base"], dtype=np.float64)
        except (TypeError, ValueError):
            pose = None
        if pose is None or pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError("end_effector.state_to_base: must be a finite 4 x 4 matrix")
        error = rigidity_error(pose)
        if error > RIGID_TOLERANCE:
            raise ValueError(
                f"end_effector.state_to_base: not a rigid transform (error {error:.2g})"
            )
    return EndEffector(rotation, pose)
