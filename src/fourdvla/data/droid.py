"""DROID's raw release -> episodes with metric depth, intrinsics and camera-to-base poses.

One raw episode is a folder (``<lab>/success/<date>/<time>/`` in the release) holding:

- ``metadata_<uuid>.json``: ``uuid``, ``current_task`` (the instruction), ``ext1_cam_serial``,
  ``ext2_cam_serial``, ``wrist_cam_serial``, ...;
- ``trajectory.h5``: per step ``observation/robot_state/cartesian_position`` (T, 6: end-effector
  position in metres and extrinsic xyz Euler angles in radians, robot base frame),
  ``observation/robot_state/gripper_position`` (T,: 0 open .. 1 closed),
  ``observation/camera_extrinsics/<serial>_left`` and ``_right`` (T, 6: camera-to-base poses in the
  same 6-D form, OpenCV camera axes) and, for the wrist camera,
  ``<serial>_left_gripper_offset`` (the camera's pose in the gripper frame), and
  ``observation/timestamp/robot_state/robot_timestamp_seconds`` / ``_nanos``;
- ``recordings/MP4/<serial>-stereo.mp4``: the rectified left and right images side by side
  (or ``<serial>_left.mp4`` and ``<serial>_right.mp4``), one frame per step;
- optionally ``recordings/depth/<serial>.h5`` (dataset ``depth``, (T, H, W), float metres or
  uint16 millimetres, 0 / NaN missing): depth from a processed release, used instead of stereo.

Calibration, best source first; each episode's metadata records which one each camera used:

- exterior cameras: ``cam2base_extrinsics.json``, then ``cam2base_extrinsic_superset.json`` (the
  improved calibration files, ``{uuid: {serial | serial_left | serial_right: 6-D pose or 4 x 4
  matrix}}``), then the per-step ``<serial>_left`` of ``trajectory.h5``;
- the wrist camera: its ``_left_gripper_offset`` composed with the gripper pose of each step,
  then the per-step ``<serial>_left``;
- intrinsics of the rectified left image: ``intrinsics.json`` of the calibration folder
  (``{uuid: {serial: {fx, fy, cx, cy, width, height}}}``, pixels at that resolution, scaled to the
  video's), then the episode folder's own ``intrinsics.json`` (``{serial: {...}}``);
- the stereo baseline: the distance between the ``_left`` and ``_right`` poses of the first step,
  else a ``baseline`` (metres) entry in the intrinsics.

Anything wrong with an episode raises ``DroidError`` with the reason; the conversion reports it and
goes on with the rest.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.data.droid_recordings import DroidError, check_serial, depth_array, stereo_frames
from fourdvla.data.episode import Episode
from fourdvla.data.shards import plan_shards, run_sharded
from fourdvla.data.stereo import StereoMatcher, stereo_depth
from fourdvla.data.trajectory import Preprocessing, Selection, Trajectory, select
from fourdvla.geometry import resize_rgbd, rigidity_error
from fourdvla.jobs import LOCAL, Backend

CAMERAS = ("exterior_1", "exterior_2", "wrist")  # store names of ext1, ext2, wrist
METADATA_SERIAL_KEYS = {
    "exterior_1": "ext1_cam_serial",
    "exterior_2": "ext2_cam_serial",
    "wrist": "wrist_cam_serial",
}
IMPROVED_FILES = ("cam2base_extrinsics.json", "cam2base_extrinsic_superset.json")
INTRINSICS_FILE = "intrinsics.json"
CONTROL_HZ = 15


@dataclass(frozen=True)
class DroidConversion:
    """How raw episodes are converted.

    Attributes:
        preprocessing: the paper's rules (``fourdvla.data.trajectory``).
        cameras: store names to convert, from ``CAMERAS``.
        depth: "stereo" (SGBM on the pairs), "array" (a processed release's depth files) or
            "auto" (the array when the episode has one, else stereo).
        exterior_stereo / wrist_stereo: SGBM settings; the wrist camera sees nearer surfaces.
        successes_only: skip failed demonstrations (metadata ``success: false``, or a
            ``failure`` folder): the paper pretrains on DROID's 76k successful trajectories.
    """

    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    cameras: tuple[str, ...] = CAMERAS
    depth: str = "auto"
    exterior_stereo: StereoMatcher = field(default_factory=lambda: StereoMatcher(min_depth=0.3))
    wrist_stereo: StereoMatcher = field(
        default_factory=lambda: StereoMatcher(min_depth=0.08, max_depth=1.5)
    )
    successes_only: bool = True

    def __post_init__(self):
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"cameras: unknown {unknown}; choose from {CAMERAS}")
        if self.depth not in ("stereo", "array", "auto"):
            raise ValueError(f"depth: {self.depth!r} is not stereo, array or auto")


class Calibration:
    """The improved calibration files of a folder (any of them may be absent), read once."""

    def __init__(self, folder: str | Path | None = None):
        self.folder = Path(folder) if folder is not None else None
        self.improved: list[tuple[str, dict]] = []
        self.intrinsics: dict = {}
        if self.folder is None:
            return
        if not self.folder.is_dir():
            raise ValueError(f"calibration: {self.folder} is not a folder")
        for name in IMPROVED_FILES:
            if (self.folder / name).exists():
                self.improved.append((name, _read_json(self.folder / name)))
        if (self.folder / INTRINSICS_FILE).exists():
            self.intrinsics = _read_json(self.folder / INTRINSICS_FILE)


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DroidError(f"{path.name}: unreadable ({exc})") from None


def pose_matrix(pose) -> np.ndarray:
    """A DROID pose -> (..., 4, 4) rigid transform. ``pose``: 6-D ``[x, y, z, rx, ry, rz]``
    (metres, extrinsic xyz Euler radians) or a 4 x 4 matrix, which must be rigid."""
    pose = np.asarray(pose, dtype=np.float64)
    if not np.isfinite(pose).all():
        raise DroidError("extrinsics are not finite")
    if pose.shape[-2:] == (4, 4):
        worst = max(rigidity_error(p) for p in pose.reshape(-1, 4, 4))
        if worst > 1e-3:
            raise DroidError(f"extrinsics are not rigid (error {worst:.2g})")
        return pose
    if pose.shape[-1] != 6:
        raise DroidError(f"extrinsics must be 6-D poses or 4 x 4 matrices, got {pose.shape}")
    matrix = np.zeros((*pose.shape[:-1], 4, 4))
    matrix[..., :3, :3] = (
        Rotation.from_euler("xyz", pose[..., 3:].reshape(-1, 3))
        .as_matrix()
        .reshape(*pose.shape[:-1], 3, 3)
    )
    matrix[..., :3, 3] = pose[..., :3]
    matrix[..., 3, 3] = 1.0
    return matrix


@dataclass
class RawEpisode:
    """The parts of one raw episode the conversion reads."""

    folder: Path
    uuid: str
    instruction: str
    serials: dict[str, str]  # store camera name -> serial
    trajectory: Trajectory
    extrinsics: dict[str, np.ndarray]  # h5 key -> (T, 6) or (T, 4, 4)
    success: bool | None = None  # metadata "success", else a success/failure folder, else unknown


def read_raw_episode(folder: str | Path) -> RawEpisode:
    """Read an episode's metadata and trajectory.h5 (not its videos)."""
    import h5py

    folder = Path(folder)
    found = sorted(folder.glob("metadata_*.json"))
    if not found:
        raise DroidError("no metadata_*.json")
    metadata = _read_json(found[0])
    missing = [k for k in ("uuid", *METADATA_SERIAL_KEYS.values()) if k not in metadata]
    if missing:
        raise DroidError(f"{found[0].name}: missing {missing}")
    instruction = str(metadata.get("current_task") or "").strip()
    if not instruction:
        raise DroidError(f"{found[0].name}: no instruction (current_task)")
    try:  # before any use: serials name the episode's video and depth files
        serials = {
            cam: check_serial(str(metadata[key])) for cam, key in METADATA_SERIAL_KEYS.items()
        }
    except DroidError as exc:
        raise DroidError(f"{found[0].name}: {exc}") from None
    path = folder / "trajectory.h5"
    if not path.exists():
        raise DroidError("no trajectory.h5")
    try:
        with h5py.File(path, "r") as f:
            state = f["observation/robot_state"]
            ee_pose = state["cartesian_position"][:]
            gripper = state["gripper_position"][:].reshape(-1)
            stamps = f.get("observation/timestamp/robot_state")
            if stamps is not None and "robot_timestamp_seconds" in stamps:
                seconds = (
                    stamps["robot_timestamp_seconds"][:] + stamps["robot_timestamp_nanos"][:] * 1e-9
                )
                seconds = seconds - seconds[0]
            else:
                seconds = np.arange(len(ee_pose)) / CONTROL_HZ
            group = f["observation/camera_extrinsics"]
            extrinsics = {key: group[key][:] for key in group}
    except OSError as exc:
        raise DroidError(f"trajectory.h5: unreadable or truncated ({exc})") from None
    except KeyError as exc:
        raise DroidError(f"trajectory.h5: missing {exc}") from None
    try:
        trajectory = Trajectory(ee_pose, gripper, seconds)
    except ValueError as exc:
        raise DroidError(f"trajectory.h5: {exc}") from None
    success = metadata.get("success")
    if success is None:  # the release files episodes under <lab>/success/ or <lab>/failure/
        parts = set(folder.parts)
        success = True if "success" in parts else False if "failure" in parts else None
    success = None if success is None else bool(success)
    uuid = str(metadata["uuid"])
    return RawEpisode(folder, uuid, instruction, serials, trajectory, extrinsics, success)


def camera_poses(raw: RawEpisode, camera: str, calibration: Calibration) -> tuple[np.ndarray, str]:
    """(T, 4, 4) left-camera-to-base poses of ``camera`` and the name of their source."""
    serial, steps = raw.serials[camera], len(raw.trajectory)
    left, right = raw.extrinsics.get(f"{serial}_left"), raw.extrinsics.get(f"{serial}_right")
    if camera == "wrist":
        offset = raw.extrinsics.get(f"{serial}_left_gripper_offset")
        if offset is not None:
            offset = np.asarray(offset)
            per_step = offset.ndim == (2 if offset.shape[-1] == 6 else 3)  # not one fixed pose
            if per_step and len(offset) != steps:
                raise DroidError(
                    f"gripper offset of {serial} has {len(offset)} steps, trajectory {steps}"
                )
            gripper = pose_matrix(raw.trajectory.ee_pose)
            return gripper @ pose_matrix(offset), "trajectory.h5 gripper offset x gripper pose"
    else:
        for name, table in calibration.improved:
            entry = table.get(raw.uuid, {})
            if serial in entry or f"{serial}_left" in entry:
                pose = pose_matrix(entry.get(serial, entry.get(f"{serial}_left")))
                return np.tile(pose, (steps, 1, 1)), name
            if f"{serial}_right" in entry and left is not None and right is not None:
                # Only the right camera was calibrated: move to the left one with the rig's
                # own left-right offset.
                right_to_left = np.linalg.inv(pose_matrix(right[0])) @ pose_matrix(left[0])
                pose = pose_matrix(entry[f"{serial}_right"]) @ right_to_left
                return np.tile(pose, (steps, 1, 1)), f"{name} (right camera)"
    if left is None:
        raise DroidError(f"no extrinsics for camera {serial} ({camera})")
    if len(left) != steps:
        raise DroidError(f"extrinsics of {serial} have {len(left)} steps, trajectory {steps}")
    return pose_matrix(left), "trajectory.h5"


def _intrinsics_entry(raw: RawEpisode, serial: str, calibration: Calibration) -> tuple[dict, str]:
    table = calibration.intrinsics.get(raw.uuid, {})
    if serial in table:
        return table[serial], INTRINSICS_FILE
    local = raw.folder / INTRINSICS_FILE
    if local.exists():
        table = _read_json(local)
        if serial in table:
            return table[serial], f"episode {INTRINSICS_FILE}"
    raise DroidError(f"no intrinsics for camera {serial}")


def intrinsics(entry: dict, size: tuple[int, int]) -> np.ndarray:
    """(3, 3) K for images of ``size`` = (height, width) from ``{fx, fy, cx, cy, width,
    height}`` (pixels at that width and height; pixel centres at +0.5)."""
    try:
        fx, fy, cx, cy = (float(entry[k]) for k in ("fx", "fy", "cx", "cy"))
        sx = size[1] / float(entry.get("width", size[1]))
        sy = size[0] / float(entry.get("height", size[0]))
    except (KeyError, TypeError, ValueError) as exc:
        raise DroidError(f"intrinsics need fx, fy, cx, cy ({exc})") from None
    if not (fx > 0 and fy > 0):
        raise DroidError(f"intrinsics: focal lengths must be positive, got {fx}, {fy}")
    return np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1.0]])


def baseline(raw: RawEpisode, serial: str, entry: dict) -> float:
    """Metres between the left and right optical centres."""
    left, right = raw.extrinsics.get(f"{serial}_left"), raw.extrinsics.get(f"{serial}_right")
    if left is not None and right is not None:
        value = float(np.linalg.norm(pose_matrix(left[0])[:3, 3] - pose_matrix(right[0])[:3, 3]))
    elif "baseline" in entry:
        value = float(entry["baseline"])
    else:
        raise DroidError(f"no stereo baseline for camera {serial}")
    if not 0.01 < value < 1.0:
        raise DroidError(f"stereo baseline of {serial} is {value:.4f} m")
    return value


def convert_episode(folder: str | Path, config: DroidConversion, calibration: Calibration):
    """One raw episode -> (Episode, Selection). Raises DroidError with the reason to skip it."""
    raw = read_raw_episode(folder)
    if config.successes_only and raw.success is False:
        raise DroidError("a failed demonstration (successes only, as the paper pretrains)")
    selection: Selection = select(raw.trajectory, config.preprocessing)
    if selection.dropped:
        raise DroidError(selection.dropped)
    steps = selection.steps
    # Every camera's calibration first: a bad one skips the episode before any decoding.
    calibrated = {
        camera: (
            camera_poses(raw, camera, calibration),
            _intrinsics_entry(raw, raw.serials[camera], calibration),
        )
        for camera in config.cameras
    }
    cameras, sources = {}, {}
    for camera, ((poses, pose_source), (entry, k_source)) in calibrated.items():
        serial = raw.serials[camera]
        left, right = stereo_frames(raw.folder, serial, steps, len(raw.trajectory))
        size = left.shape[1:3]
        K = intrinsics(entry, size)
        depth = (
            depth_array(raw.folder, serial, steps, len(raw.trajectory), size)
            if config.depth != "stereo"
            else None
        )
        if depth is None and config.depth == "array":
            raise DroidError(f"no depth file for camera {serial}")
        depth_source = "depth file"
        if depth is None:
            matcher = config.wrist_stereo if camera == "wrist" else config.exterior_stereo
            b = baseline(raw, serial, entry)
            depth = np.stack(
                [
                    stereo_depth(lf, rf, K[0, 0], b, matcher)
                    for lf, rf in zip(left, right, strict=True)
                ]
            )
            depth_source = f"SGBM stereo, baseline {b:.4f} m"
        rgb = left
        if config.preprocessing.image_size is not None:
            rgb, depth, K = resize_rgbd(left, depth, K, config.preprocessing.image_size)
        cameras[camera] = {
            "rgb": np.asarray(rgb),
            "depth": np.asarray(depth),
            "K": np.tile(K, (len(steps), 1, 1)),
            "cam_to_base": poses[steps],
        }
        sources[camera] = {
            "serial": serial,
            "extrinsics": pose_source,
            "intrinsics": k_source,
            "depth": depth_source,
        }
    trajectory = raw.trajectory
    proprio = np.concatenate([trajectory.ee_pose[steps], trajectory.gripper[steps, None]], axis=1)
    metadata = {
        "source": "droid raw",
        "uuid": raw.uuid,
        "folder": str(raw.folder),
        "robot": "franka_panda",
        "control_hz": CONTROL_HZ,
        "action_units": "metres and radians, base frame (x15 / x5 by droid_scale at training)",
        "action_rotation": "euler_xyz",  # R_target R_current^T as extrinsic xyz Euler angles
        "calibration": sources,
        "steps_recorded": len(trajectory),
        "stationary_removed": selection.stationary_removed,
        "downsampled_away": selection.downsampled_away,
    }
    episode = Episode(
        instruction=raw.instruction,
        actions=selection.actions,
        cameras=cameras,
        timestamps=trajectory.timestamps[steps],
        proprio=proprio.astype(np.float32),
        metadata=metadata,
    )
    return episode, selection


def episode_name(folder: str | Path, root: str | Path) -> str:
    """A store name from the episode's path under the release root (``lab_success_date_time``)."""
    # Absolute, not resolved: a release assembled from symbolic links keeps its own names.
    relative = Path(os.path.abspath(folder)).relative_to(os.path.abspath(root))
    return "_".join(relative.parts) or Path(folder).name


def find_episodes(root: str | Path) -> list[Path]:
    """Every folder under ``root`` (symbolic links followed) with a ``trajectory.h5`` or a
    ``metadata_*.json``, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder")
    found = [
        Path(folder)
        for folder, _, files in os.walk(root, followlinks=True)
        if "trajectory.h5" in files
        or any(f.startswith("metadata_") and f.endswith(".json") for f in files)
    ]
    return sorted(found)


_CALIBRATION: dict[str | None, Calibration] = {}


@dataclass(frozen=True)
class DroidConverter:
    """Converts raw episodes under ``root`` (picklable: sent to the worker processes)."""

    root: str
    config: DroidConversion
    calibration: str | None = None
    opencv_threads: int | None = None  # per process; None leaves OpenCV's default (all cores)

    def name(self, source: str) -> str:
        return episode_name(source, self.root)

    def __call__(self, source: str):
        if self.calibration not in _CALIBRATION:  # read once per process
            _CALIBRATION[self.calibration] = Calibration(self.calibration)
            if self.opencv_threads is not None:
                import cv2

                cv2.setNumThreads(self.opencv_threads)
        episode, selection = convert_episode(source, self.config, _CALIBRATION[self.calibration])
        counts = {
            "frames_recorded": int(episode.metadata["steps_recorded"]),
            "stationary_removed": selection.stationary_removed,
            "downsampled_away": selection.downsampled_away,
        }
        return episode, counts


def convert_droid(
    root: str | Path,
    out: str | Path,
    config: DroidConversion = DroidConversion(),
    calibration: str | Path | None = None,
    workers: int = 1,
    episodes_per_shard: int = 64,
    limit: int | None = None,
    progress: bool = True,
    backend: Backend = LOCAL,
) -> dict:
    """Convert the raw episodes under ``root`` into a sharded dataset at ``out``
    (``fourdvla.data.shards``) over ``workers`` of ``backend``. Returns the conversion
    report."""
    from dataclasses import asdict

    if calibration is not None:
        Calibration(calibration)  # fail now on a bad folder, not in every worker
    sources = find_episodes(root)[:limit]
    if not sources:
        raise ValueError(f"{root}: no DROID episode (no trajectory.h5 or metadata_*.json)")
    settings = {
        "source": "droid raw",
        "root": str(Path(root).resolve()),
        "calibration": str(Path(calibration).resolve()) if calibration else None,
        "episodes_per_shard": episodes_per_shard,
        "conversion": asdict(config),
    }
    # SGBM runs on every core by itself; several workers share the cores instead of fighting,
    # and a Ray worker uses the CPUs it asked for.
    threads = max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None
    if backend.kind == "ray":
        threads = max(1, int(backend.cpus))
    converter = DroidConverter(
        str(root), config, str(calibration) if calibration else None, opencv_threads=threads
    )
    plans = plan_shards(sources, episodes_per_shard)
    return run_sharded(plans, out, converter, settings, workers, progress, backend)
