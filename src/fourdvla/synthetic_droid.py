"""Small episodes in DROID's raw release layout, rendered in a LIBERO scene with known truth.

DROID itself cannot be downloaded on every machine, so the DROID converter is tested and
benchmarked on episodes that have its layout (``fourdvla.data.droid`` documents it) and come from
the simulator: two exterior stereo cameras (ZED 2 style, 12 cm baseline) on the MV-Bench circle
and a wrist stereo camera (ZED mini style, 6.3 cm) at the pose of ``robot0_eye_in_hand``, each
pair parallel and rectified by construction, with the true depth, K and camera-to-base poses saved
beside the episode (``fourdvla_truth.npz``, which the converter never reads).

As in DROID, the per-step extrinsics in ``trajectory.h5`` are the "noisy" original calibration:
here the true exterior poses perturbed by ``extrinsic_noise`` (metres / radians), while the
improved calibration file the episode's calibration folder gets (``cam2base_extrinsics.json``)
holds the true poses; the wrist camera's pose is stored as its fixed offset from the gripper.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.data.droid import CONTROL_HZ
from fourdvla.geometry import look_at
from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG, CameraSpec
from fourdvla.sim.env import LiberoEnv
from fourdvla.sim.rollout import render_states, rollout

EXTERIOR_BASELINE = 0.12  # metres, ZED 2
WRIST_BASELINE = 0.063  # metres, ZED mini
WRIST_FOVY = 70.0
FINGER_OPEN = 0.04  # metres per Panda finger fully open


def pose6(matrix: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform -> DROID's ``[x, y, z, rx, ry, rz]`` (metres; extrinsic xyz Euler,
    radians)."""
    matrix = np.asarray(matrix)
    rot = Rotation.from_matrix(matrix[..., :3, :3]).as_euler("xyz")
    return np.concatenate([matrix[..., :3, 3], rot], axis=-1)


def _right_of(spec: CameraSpec, baseline: float, name: str) -> CameraSpec:
    """The camera ``baseline`` metres along ``spec``'s +x axis (OpenCV), looking the same way."""
    x_axis = look_at(spec.position, spec.target)[:3, 0]
    shift = baseline * x_axis
    return CameraSpec(
        name,
        tuple(np.add(spec.position, shift)),
        tuple(np.add(spec.target, shift)),
        spec.fovy,
    )


@dataclass(frozen=True)
class DroidLayoutEpisode:
    """What to render: a LIBERO task's expert rollout (every ``stride``-th state, at most
    ``max_steps``), at ``height`` x ``width`` per eye. ``hold`` = (step, n) repeats state ``step``
    n extra times, a stationary run. Serials name the cameras as DROID's metadata does."""

    suite: str = "libero_spatial"
    task: int = 0
    init_state: int = 0
    height: int = 252
    width: int = 448
    stride: int = 4
    max_steps: int = 12
    hold: tuple[int, int] | None = None
    azimuths: tuple[int, int] = (30, 300)
    serials: tuple[str, str, str] = ("21000001", "21000002", "13000003")  # ext1, ext2, wrist
    extrinsic_noise: float = 0.02
    lab: str = "SIM"


class DroidLayoutWriter:
    """Renders episodes of one task; keeps the simulator between episodes."""

    def __init__(self, config: DroidLayoutEpisode):
        self.config = config
        ext1, ext2, wrist = config.serials
        specs = []
        for serial, azimuth in zip((ext1, ext2), config.azimuths, strict=True):
            left = LIBERO_TABLETOP_RIG.camera(azimuth)
            left = CameraSpec(f"{serial}_left", left.position, left.target, left.fovy)
            specs += [left, _right_of(left, EXTERIOR_BASELINE, f"{serial}_right")]
        # The wrist pair is moved to the hand's camera at every step (fixed cameras, re-placed).
        for eye in ("left", "right"):
            specs.append(CameraSpec(f"{wrist}_{eye}", (1.0, 0.0, 2.0), (0.0, 0.0, 1.0), WRIST_FOVY))
        self.env = LiberoEnv(
            config.suite,
            config.task,
            cameras=tuple(s.name for s in specs),
            extra_cameras=specs,
            height=config.height,
            width=config.width,
            hard_reset=False,
        )

    def close(self) -> None:
        self.env.close()

    def _place_wrist(self) -> None:
        from robosuite.utils import camera_utils  # the sim extra, imported by the LiberoEnv

        sim, wrist = self.env.sim, self.config.serials[2]
        hand = camera_utils.get_camera_extrinsic_matrix(sim, "robot0_eye_in_hand")  # OpenCV
        for eye, offset in (("left", 0.0), ("right", WRIST_BASELINE)):
            cam = sim.model.camera_name2id(f"{wrist}_{eye}")
            position = hand[:3, 3] + offset * hand[:3, 0]
            mujoco_axes = hand[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo looks along -z
            x, y, z, w = Rotation.from_matrix(mujoco_axes).as_quat()
            sim.model.cam_pos[cam] = position
            sim.model.cam_quat[cam] = (w, x, y, z)
        sim.forward()

    def _states(self) -> np.ndarray:
        c = self.config
        states = rollout(self.env, c.init_state).states[:: c.stride][: c.max_steps]
        if c.hold is not None:
            step, extra = c.hold
            states = np.concatenate(
                [
                    states[: step + 1],
                    np.repeat(states[step : step + 1], extra, 0),
                    states[step + 1 :],
                ]
            )
        return states

    def write(self, episode_dir: str | Path, calibration_dir: str | Path | None = None) -> Path:
        """Render one episode into ``episode_dir`` (DROID's raw layout). With
        ``calibration_dir``, add the episode's entries to its ``cam2base_extrinsics.json`` and
        ``intrinsics.json`` (created or extended). Returns the episode folder."""
        c = self.config
        episode_dir = Path(episode_dir)
        (episode_dir / "recordings" / "MP4").mkdir(parents=True, exist_ok=True)
        uuid = f"{c.lab}+{episode_dir.name}"
        frames, proprio = render_states(self.env, self._states(), self._place_wrist)
        ee_pose = proprio[:, :6].astype(np.float64)
        fingers = np.abs(proprio[:, 6:8]).sum(axis=1).astype(np.float64)
        gripper = np.clip(1.0 - fingers / (2 * FINGER_OPEN), 0.0, 1.0)
        improved, intrinsics, truth = self._write_trajectory(
            episode_dir, frames, ee_pose, gripper, np.random.default_rng(zlib.crc32(uuid.encode()))
        )
        ext1, ext2, wrist = c.serials
        metadata = {
            "uuid": uuid,
            "lab": c.lab,
            "current_task": self.env.instruction,
            "trajectory_length": len(ee_pose),
            "success": True,
            "ext1_cam_serial": ext1,
            "ext2_cam_serial": ext2,
            "wrist_cam_serial": wrist,
            "hdf5_path": "trajectory.h5",
            "ext1_mp4_path": f"recordings/MP4/{ext1}.mp4",
            "ext2_mp4_path": f"recordings/MP4/{ext2}.mp4",
            "wrist_mp4_path": f"recordings/MP4/{wrist}.mp4",
        }
        (episode_dir / f"metadata_{uuid}.json").write_text(json.dumps(metadata, indent=2))
        np.savez_compressed(episode_dir / "fourdvla_truth.npz", ee_pose=ee_pose, **truth)
        if calibration_dir is not None:
            calibration_dir = Path(calibration_dir)
            calibration_dir.mkdir(parents=True, exist_ok=True)
            for file, entry in (
                ("cam2base_extrinsics.json", improved),
                ("intrinsics.json", intrinsics),
            ):
                path = calibration_dir / file
                data = json.loads(path.read_text()) if path.exists() else {}
                data[uuid] = {k: v for k, v in entry.items()}
                path.write_text(json.dumps(data, indent=1, default=float))
        return episode_dir

    def _write_trajectory(self, episode_dir: Path, frames, ee_pose, gripper, rng):
        """``trajectory.h5`` and the stereo videos. Returns the improved exterior calibration,
        the intrinsics per serial and the truth arrays (depth, K, cam_to_base per serial)."""
        import h5py  # the sim extra

        c = self.config
        wrist = c.serials[2]
        steps = len(ee_pose)
        ee_matrix = np.tile(np.eye(4), (steps, 1, 1))
        ee_matrix[:, :3, :3] = Rotation.from_euler("xyz", ee_pose[:, 3:]).as_matrix()
        ee_matrix[:, :3, 3] = ee_pose[:, :3]
        truth, improved, intrinsics = {}, {}, {}
        with h5py.File(episode_dir / "trajectory.h5", "w") as f:
            f["observation/robot_state/cartesian_position"] = ee_pose
            f["observation/robot_state/gripper_position"] = gripper
            seconds = np.arange(steps) / CONTROL_HZ
            f["observation/timestamp/robot_state/robot_timestamp_seconds"] = seconds.astype(int)
            f["observation/timestamp/robot_state/robot_timestamp_nanos"] = np.round(
                seconds % 1 * 1e9
            ).astype(np.int64)
            f["action/cartesian_position"] = np.concatenate([ee_pose[1:], ee_pose[-1:]])
            f["action/gripper_position"] = np.concatenate([gripper[1:], gripper[-1:]])
            for serial in c.serials:
                left, right = frames[f"{serial}_left"], frames[f"{serial}_right"]
                poses = {"left": left["cam_to_base"], "right": right["cam_to_base"]}
                if serial != wrist:
                    noise = np.concatenate(
                        [rng.normal(0, c.extrinsic_noise, 3), rng.normal(0, c.extrinsic_noise, 3)]
                    )
                    improved[serial] = pose6(poses["left"][0]).tolist()
                    for eye, pose in poses.items():
                        f[f"observation/camera_extrinsics/{serial}_{eye}"] = pose6(pose) + noise
                else:
                    for eye, pose in poses.items():
                        f[f"observation/camera_extrinsics/{serial}_{eye}"] = pose6(pose)
                    offset = np.linalg.inv(ee_matrix) @ poses["left"]
                    f[f"observation/camera_extrinsics/{serial}_left_gripper_offset"] = pose6(offset)
                K = left["K"][0]
                intrinsics[serial] = {
                    "fx": K[0, 0],
                    "fy": K[1, 1],
                    "cx": K[0, 2],
                    "cy": K[1, 2],
                    "width": c.width,
                    "height": c.height,
                }
                side_by_side = np.concatenate([left["rgb"], right["rgb"]], axis=2)
                write_video(
                    episode_dir / "recordings" / "MP4" / f"{serial}-stereo.mp4", side_by_side
                )
                truth[f"{serial}_depth"] = left["depth"]
                truth[f"{serial}_K"] = left["K"]
                truth[f"{serial}_cam_to_base"] = left["cam_to_base"]
        return improved, intrinsics, truth


def write_video(path: str | Path, frames: np.ndarray, fps: int = CONTROL_HZ, crf: int = 12) -> None:
    """(T, H, W, 3) uint8 RGB -> H.264 MP4 (as DROID's recordings), near-lossless at crf 12."""
    import av  # the droid extra

    frames = np.asarray(frames)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(crf)}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
