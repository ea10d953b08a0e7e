"""``fourdvla calib check``: does a calibration file fit the robot? A wrong extrinsic is the
commonest way to break a 3D policy, and it shows at once in pictures.

Over one stored episode, the end-effector position (``state[:3]``, in the frame the file's
``end_effector.state_to_base`` takes to the base) is projected into every calibrated camera with
the file's K (scaled to the stored images) and pose (``cam_to_base``, or ``ee_pose @ cam_to_ee``
for an eye-in-hand camera), with ``geometry.project``. Written to ``out``:

- ``overlay_<camera>.png``: the first, middle and last frames, the file's projection as a red
  cross (and, on a simulator episode, the true one as a green circle);
- ``overlay.mp4``: every frame of every camera side by side, marked the same way;
- ``pointcloud.png``: each camera's depth at the first step lifted into the base frame with the
  file's calibration (``geometry.backproject``), coloured by its image, with the base axes
  (x red, y green, z blue) and the end effector: with a right calibration the cameras' clouds
  coincide and the hand sits where the gripper is;
- ``calib_check.json``: per camera, where the projections fall and, on a simulator episode (its
  metadata names a ``simulator``: the stored K and ``cam_to_base`` are the truth), the error
  against the truth: the end effector's reprojection error (pixels) and the camera's position
  (m) and orientation (degrees) errors.

``fourdvla calib libero`` writes the calibration file of a LIBERO scene for openpi's LIBERO
harness (``--adapter openpi-libero``), read from the simulator (``libero_cell``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.calibration import Calibration
from fourdvla.data.episode import EpisodeReader
from fourdvla.data.store import EpisodeStore
from fourdvla.geometry import backproject, project

RED, GREEN = (255, 40, 40), (40, 230, 40)
MIN_SIDE = 256  # pixels: small stored images are enlarged (nearest) so the markers show
CLOUD_POINTS = 6000  # per camera, drawn at random from the valid depth pixels
WORKSPACE_M = 0.6  # the point cloud's half width at least, metres


def libero_cell(suite: str, task: int, size: int = 256) -> dict:
    """The calibration file (as a dict) of a LIBERO scene as openpi's LIBERO harness sees it:
    ``agentview`` fixed and ``robot0_eye_in_hand`` eye-in-hand, K for ``size`` x ``size``
    upright images, and the end-effector pose of the harness's state: robosuite's
    ``robot0_eef_pos`` (the grip site) and ``robot0_eef_quat`` (the hand body's orientation),
    both in the simulator's world frame, hence ``state_to_base`` the world-to-base transform.
    The hand-eye transform is read at the first init state after the wait steps; it is rigid,
    so any state gives the same."""
    from fourdvla.sim.env import LiberoEnv  # the sim extra

    cameras = ("agentview", "robot0_eye_in_hand")
    env = LiberoEnv(suite, task, cameras, height=size, width=size, hard_reset=False)
    try:
        env.reset(0, seed=0)
        robot = env.raw.robots[0]
        hand = env.sim.model.body_name2id(robot.robot_model.eef_name)
        state_pose = np.eye(4)  # the pose openpi's state names, world frame
        state_pose[:3, :3] = env.sim.data.body_xmat[hand].reshape(3, 3)
        state_pose[:3, 3] = env.sim.data.site_xpos[robot.eef_site_id]
        base = env.base_pose()
        front, wrist = env.camera(cameras[0]), env.camera(cameras[1])
    finally:
        env.close()
    hand_eye = np.linalg.inv(state_pose) @ base @ wrist["cam_to_base"]
    return {
        "cameras": {
            cameras[0]: {
                "image_size": [size, size],
                "K": front["K"].tolist(),
                "cam_to_base": front["cam_to_base"].tolist(),
            },
            cameras[1]: {
                "image_size": [size, size],
                "K": wrist["K"].tolist(),
                "cam_to_ee": hand_eye.tolist(),
            },
        },
        "end_effector": {"rotation": "rotvec", "state_to_base": np.linalg.inv(base).tolist()},
    }


def open_episode(path: str | Path, name: str | None = None) -> EpisodeReader:
    """An episode file, or the episode ``name`` (default: the first) of a store folder."""
    path = Path(path)
    if path.is_dir():
        store = EpisodeStore(path)
        if not len(store):
            raise ValueError(f"episode: the store {path} holds no episode")
        if name is not None and name not in store:
            raise ValueError(f"episode: the store {path} has no episode {name!r}")
        return store.open(name or store.names()[0])
    if name is not None:
        raise ValueError("episode: --episode names an episode of a store folder, not of a file")
    return EpisodeReader(path)


def check_calibration(calibration: Calibration, reader: EpisodeReader, out: str | Path) -> dict:
    """Project the end effector into every calibrated camera of ``reader``'s episode, write the
    overlays, the video and the point cloud into ``out``, and return the report (also written
    as ``calib_check.json``)."""
    out = Path(out)
    cameras = [c for c in calibration.cameras if c in reader.cameras]
    if not cameras:
        raise ValueError(
            f"cameras: none of the file's {sorted(calibration.cameras)} is in the episode "
            f"(it has {reader.cameras})"
        )
    state = reader.proprio()
    if state is None or state.shape[1] < 3:
        raise ValueError("episode: has no proprioception with the end-effector position")
    eye_in_hand = [c for c in cameras if calibration.cameras[c].eye_in_hand]
    if eye_in_hand and state.shape[1] < 6:
        raise ValueError(f"episode: eye-in-hand cameras {eye_in_hand} need the pose in its state")
    truth = "simulator" in reader.metadata
    frame = calibration.end_effector.state_to_base
    ee = state[:, :3] @ frame[:3, :3].T + frame[:3, 3]  # base frame, metres
    marked: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    report: dict = {
        "episode": str(reader.path),
        "steps": len(reader),
        "truth": truth,
        "not_calibrated": [c for c in reader.cameras if c not in calibration.cameras],
        "cameras": {},
    }
    for name in cameras:
        rows = [_step(calibration, name, reader, state, ee, t, truth) for t in range(len(reader))]
        marked[name] = [row.pop("image") for row in rows]
        report["cameras"][name] = _summary(rows, truth)
    out.mkdir(parents=True, exist_ok=True)
    _overlays(marked, out)
    _video(marked, out / "overlay.mp4", reader.metadata.get("control_hz", 10))
    _point_cloud(calibration, reader, cameras, state, ee, out / "pointcloud.png")
    report["outputs"] = sorted({p.name for p in out.iterdir()} | {"calib_check.json"})
    (out / "calib_check.json").write_text(json.dumps(report, indent=2))
    return report


def _step(calibration, name, reader, state, ee, t, truth: bool) -> dict:
    """One frame: the file's projection of the end effector, the truth's and their errors."""
    camera = calibration.cameras[name]
    stored = reader.frame(name, t)
    ee_pose = calibration.end_effector.pose(state[t]) if camera.eye_in_hand else None
    K = camera.intrinsics(stored["rgb"].shape[:2], name)
    pose = camera.pose(ee_pose)
    uv, depth = project(ee[t], K, pose)
    row = {"uv": uv, "in_view": _in_view(uv, depth, stored["rgb"].shape)}
    marks = [(uv, depth, RED, "cross")]
    if truth:
        true_uv, true_depth = project(ee[t], stored["K"], stored["cam_to_base"])
        row["error_px"] = float(np.linalg.norm(uv - true_uv))
        row["position_error_m"] = float(np.linalg.norm(pose[:3, 3] - stored["cam_to_base"][:3, 3]))
        turn = Rotation.from_matrix(pose[:3, :3].T @ stored["cam_to_base"][:3, :3])
        row["rotation_error_deg"] = float(np.degrees(turn.magnitude()))
        marks.append((true_uv, true_depth, GREEN, "circle"))
    row["image"] = _marked(stored["rgb"], marks)
    return row


def _in_view(uv, depth, shape) -> bool:
    return bool(depth > 0 and 0 <= uv[0] < shape[1] and 0 <= uv[1] < shape[0])


def _summary(rows: list[dict], truth: bool) -> dict:
    summary = {"in_view_fraction": float(np.mean([r["in_view"] for r in rows]))}
    if truth:
        for key in ("error_px", "position_error_m", "rotation_error_deg"):
            values = np.array([r[key] for r in rows])
            summary[key] = {"mean": float(values.mean()), "max": float(values.max())}
    return summary


def _marked(rgb: np.ndarray, marks) -> np.ndarray:
    """``rgb`` enlarged to at least MIN_SIDE pixels a side, with each projection drawn (in front
    of the camera only; a mark outside the image is clipped away)."""
    from PIL import Image, ImageDraw  # with matplotlib (the sim extra)

    scale = max(1, int(np.ceil(MIN_SIDE / min(rgb.shape[:2]))))
    image = Image.fromarray(np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1))
    draw = ImageDraw.Draw(image)
    size = max(4, image.width // 40)
    for uv, depth, colour, shape in marks:
        if not depth > 0:
            continue
        u, v = uv * scale
        if shape == "cross":
            draw.line([(u - size, v - size), (u + size, v + size)], fill=colour, width=2)
            draw.line([(u - size, v + size), (u + size, v - size)], fill=colour, width=2)
        else:
            draw.ellipse([(u - size, v - size), (u + size, v + size)], outline=colour, width=2)
    return np.asarray(image)


def _side_by_side(images: list[np.ndarray]) -> np.ndarray:
    height = max(i.shape[0] for i in images)
    padded = [np.pad(i, ((0, height - i.shape[0]), (0, 0), (0, 0))) for i in images]
    joined = np.concatenate(padded, axis=1)
    # Even sides: the H.264 encoder's 4:2:0 chroma needs them.
    return np.pad(joined, ((0, joined.shape[0] % 2), (0, joined.shape[1] % 2), (0, 0)))


def _overlays(marked: dict[str, list[np.ndarray]], out: Path) -> None:
    import imageio.v2 as imageio  # the sim extra

    for name, frames in marked.items():
        picks = sorted({0, len(frames) // 2, len(frames) - 1})
        imageio.imwrite(out / f"overlay_{name}.png", _side_by_side([frames[i] for i in picks]))


def _video(marked: dict[str, list[np.ndarray]], path: Path, fps: float) -> None:
    import imageio.v2 as imageio  # the sim extra (imageio-ffmpeg)

    frames = [_side_by_side(list(step)) for step in zip(*marked.values(), strict=True)]
    imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)


def _point_cloud(calibration, reader, cameras, state, ee, path: Path) -> None:
    """The first step's depth of every camera in the base frame, with the base axes."""
    import matplotlib  # the sim extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    fig = plt.figure(figsize=(11, 5.5))
    clouds = []
    for name in cameras:
        camera, stored = calibration.cameras[name], reader.frame(name, 0)
        ee_pose = calibration.end_effector.pose(state[0]) if camera.eye_in_hand else None
        K = camera.intrinsics(stored["rgb"].shape[:2], name)
        points = backproject(stored["depth"], K, camera.pose(ee_pose))
        valid = np.isfinite(points).all(axis=-1)
        pick = rng.permutation(int(valid.sum()))[:CLOUD_POINTS]
        clouds.append((name, points[valid][pick], stored["rgb"][valid][pick] / 255.0))
    # The workspace: a cube around the base origin and the hand (far floor points would
    # shrink it to nothing), half as wide again as their distance, at least WORKSPACE_M.
    centre = ee[0] / 2
    half = max(WORKSPACE_M, 0.75 * float(np.linalg.norm(ee[0])))
    axis = half / 2
    for i, (elevation, azimuth) in enumerate(((25, -60), (89, -90))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        for name, points, colours in clouds:
            inside = (np.abs(points - centre) <= half).all(axis=1)
            ax.scatter(*points[inside].T, c=colours[inside], s=1, depthshade=False, label=name)
        for direction, colour, label in zip(np.eye(3), "rgb", "xyz", strict=True):
            ax.quiver(0, 0, 0, *(axis * direction), color=colour, linewidth=2)
            ax.text(*(1.1 * axis * direction), f"base {label}", color=colour)
        ax.scatter(*ee[0], color="magenta", s=60, marker="*", label="end effector")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.view_init(elev=elevation, azim=azimuth)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_title("perspective" if i == 0 else "from above")
        if i == 1:
            ax.set_zticks([])  # seen end on: its labels would pile up
    legend = fig.axes[0].legend(loc="upper left", fontsize=7)
    for handle in legend.legend_handles[: len(clouds)]:
        handle.set_sizes([20])
    fig.suptitle("depth at step 0 in the robot base frame, with the file's calibration")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
