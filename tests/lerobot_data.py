"""Tiny DROID-layout datasets in LeRobot v3 form, written with pyarrow and PyAV, for the reader
tests: every frame carries its index in its pixels, (R, G, B) = (10 + 4 * i, 60, camera
constant), i the frame's index in its mp4, so a test can tell which frame was read, whether the
camera mapping is right and whether BGR was converted to RGB."""

import json

import numpy as np

from fourdvla.data.trajectory import Preprocessing, Trajectory, select

FPS = 15
SIZE = (32, 48)  # (height, width) of the source frames
CAMERAS = {"exterior_1": 40, "exterior_2": 120, "wrist": 200}  # store name -> blue value
LEROBOT_KEYS = {
    "exterior_1": "observation.images.exterior_1_left",
    "exterior_2": "observation.images.exterior_2_left",
    "wrist": "observation.images.wrist_left",
}


def frames(count: int, blue: int, first: int = 0) -> np.ndarray:
    """(count, H, W, 3) uniform RGB frames numbered first .. first + count - 1."""
    out = np.empty((count, *SIZE, 3), np.uint8)
    for k in range(count):
        out[k] = (10 + 4 * (first + k), 60, blue)
    return out


def states(steps: int, seed: int, still: tuple[int, int] | None = None):
    """A moving end-effector (pose (T, 6) float32, gripper (T,) float32); frames still[0] ..
    still[1] - 1 repeat the state of frame still[0] - 1 (a stationary run)."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None]
    pose = np.concatenate(
        [0.4 + 0.01 * t, 0.1 - 0.005 * t, 0.3 + 0.002 * t, 0.02 * t, 0 * t, t * 0.01], 1
    )
    pose = pose + rng.normal(0, 1e-3, pose.shape)
    gripper = np.linspace(0, 1, steps)
    if still is not None:
        pose[still[0] : still[1]] = pose[still[0] - 1]
        gripper[still[0] : still[1]] = gripper[still[0] - 1]
    return pose.astype(np.float32), gripper.astype(np.float32)


def expected_selection(pose, gripper, preprocessing):
    trajectory = Trajectory(pose.astype(np.float64), gripper, np.arange(len(pose)) / FPS)
    return select(trajectory, preprocessing)


def write_mp4(path, video: np.ndarray) -> None:
    """Lossless H.264 (RGB), a keyframe every 5 frames so that seeking has work to do."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264rgb", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = SIZE[1], SIZE[0], "rgb24"
        stream.options = {"crf": "0", "g": "5"}
        for image in video:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


# ---------------------------------------------------------------------------------------------
# LeRobotDataset v3


# episode -> (frames, data/video file index, stationary run, task)
LEROBOT_EPISODES = {
    0: (16, 0, None, "pick up the cup"),  # file 0, frames 0..15
    1: (20, 0, (5, 10), "open the drawer"),  # file 0, frames 16..35, 5 stationary
    2: (20, 0, None, "wipe the table"),  # file 0, frames 36..55: too long
    3: (14, 1, None, "close the lid"),  # file 1: its wrist video has only 8 frames
    4: (12, 2, None, "stack the blocks"),  # file 2: its exterior_1 mp4 is cut in half
}
LEROBOT_PREPROCESSING = Preprocessing(image_size=(24, 40), max_actions=16, downsample_to=10)


def build_lerobot(root):
    """A LeRobotDataset v3.0 in the layout of lerobot/droid_1.0.1 (only the columns read)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info = {
        "codebase_version": "v3.0",
        "robot_type": "franka",
        "fps": FPS,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            **{key: {"dtype": "video", "shape": [*SIZE, 3]} for key in LEROBOT_KEYS.values()},
            "observation.state.cartesian_position": {"dtype": "float32", "shape": [6]},
            "observation.state.gripper_position": {"dtype": "float32", "shape": [1]},
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    tasks = [task for *_, task in LEROBOT_EPISODES.values()]
    pq.write_table(
        pa.table({"task_index": range(len(tasks)), "__index_level_0__": tasks}),
        root / "meta" / "tasks.parquet",
    )
    truth, data, meta, offset, index = {}, {}, [], {}, 0
    for ep, (count, file, still, _task) in LEROBOT_EPISODES.items():
        pose, gripper = states(count, seed=ep, still=still)
        first = offset.get(file, 0)
        offset[file] = first + count
        truth[ep] = (pose, gripper, first)
        rows = data.setdefault(file, {k: [] for k in ("index", "episode_index", "frame_index")})
        rows.setdefault("timestamp", []).extend(np.arange(count) / FPS)
        rows.setdefault("task_index", []).extend([ep] * count)
        # ep 0's instruction comes from this column; empty elsewhere, so the task is used.
        rows.setdefault("language_instruction", []).extend(
            ["pick up the cup (column)" if ep == 0 else ""] * count
        )
        rows.setdefault("pose", []).extend(pose.tolist())
        rows.setdefault("gripper", []).extend(gripper[:, None].tolist())
        rows["index"].extend(range(index, index + count))
        rows["episode_index"].extend([ep] * count)
        rows["frame_index"].extend(range(count))
        row = {
            "episode_index": ep,
            "tasks": [tasks[ep]],
            "length": count,
            "data/chunk_index": 0,
            "data/file_index": file,
            "dataset_from_index": index,
            "dataset_to_index": index + count,
            "stats/observation.state.gripper_position/mean": [0.5],
        }
        for key in LEROBOT_KEYS.values():
            row[f"videos/{key}/chunk_index"] = 0
            row[f"videos/{key}/file_index"] = file
            row[f"videos/{key}/from_timestamp"] = first / FPS
            row[f"videos/{key}/to_timestamp"] = (first + count) / FPS
        meta.append(row)
        index += count
    for file, rows in data.items():
        path = root / info["data_path"].format(chunk_index=0, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = {k: v for k, v in rows.items() if k not in ("pose", "gripper")}
        table["timestamp"] = pa.array(table["timestamp"], pa.float32())
        table["observation.state.cartesian_position"] = pa.array(
            rows["pose"], pa.list_(pa.float32(), 6)
        )
        table["observation.state.gripper_position"] = pa.array(
            rows["gripper"], pa.list_(pa.float32())
        )
        pq.write_table(pa.table(table), path)
    episodes = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    episodes.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(meta), episodes)
    for file, count in offset.items():
        for name, key in LEROBOT_KEYS.items():
            path = root / info["video_path"].format(video_key=key, chunk_index=0, file_index=file)
            short = file == 1 and name == "wrist"
            write_mp4(path, frames(8 if short else count, CAMERAS[name]))
            if file == 2 and name == "exterior_1":
                path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return truth
