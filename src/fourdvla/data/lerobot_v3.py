"""LeRobot's port of DROID (LeRobotDataset v3.0, ``lerobot/droid_1.0.1``) -> the episode store,
with depth missing (``fourdvla.data.rgb_only`` says what the episodes hold).

The layout read, as LeRobot's own writer lays it out (the tests build a miniature):
``meta/info.json`` (``codebase_version`` "v3.x", ``fps``, ``features``, ``data_path`` and
``video_path`` templates with ``chunk_index`` / ``file_index`` / ``video_key``);
``meta/episodes/chunk-*/file-*.parquet``, one row per episode: ``episode_index``, ``tasks``,
``length``, ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
``dataset_to_index`` and per video key ``videos/<key>/{chunk_index, file_index, from_timestamp,
to_timestamp}``; ``meta/tasks.parquet``. Several episodes share one data parquet and one mp4 per
camera: frame i of an episode is the frame of the mp4 shown at ``from_timestamp + timestamp_i``
(seconds), inside [from_timestamp, to_timestamp), which is how LeRobot itself queries its videos.

pyarrow and av come with the ``droid`` extra; they are imported where they are used, so the rest
of the package runs without them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np

from fourdvla.data.episode import Episode
from fourdvla.data.rgb_only import (
    PAPER_PREPROCESSING,
    SkipEpisode,
    convert_items,
    first_text,
    rgb_only_episode,
    select_or_skip,
)
from fourdvla.data.trajectory import Preprocessing, Trajectory

# Store camera name -> LeRobot video key (the first one present in info.json is used).
LEROBOT_CAMERAS = {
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


def read_info(root: str | Path) -> dict:
    """``meta/info.json`` of a v3 dataset. ValueError naming the file if missing or not v3."""
    path = Path(root) / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: missing or unreadable ({exc})") from None
    if not isinstance(info, dict):
        raise ValueError(f"{path}: not a JSON object")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(f"{path}: codebase_version {version!r}; only LeRobotDataset v3.x is read")
    for key in ("fps", "features", "data_path", "video_path"):
        if not info.get(key):
            raise ValueError(f"{path}: no {key!r}")
    return info


def _episode_rows(root: Path) -> list[dict]:
    """Rows of ``meta/episodes/*/*.parquet`` (without the per-episode stats), by episode."""
    import pyarrow.parquet as pq  # the droid extra

    folder = root / "meta" / "episodes"
    files = sorted(folder.glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{folder}: no episode metadata parquet files")
    rows = []
    for path in files:
        names = pq.read_schema(path).names
        columns = [c for c in names if not c.startswith("stats/")]
        rows.extend(pq.read_table(path, columns=columns).to_pylist())
    return sorted(rows, key=lambda r: r["episode_index"])


def _task_names(root: Path) -> dict[int, str]:
    """task_index -> task from ``meta/tasks.parquet`` (the task is the pandas index column)."""
    import pyarrow.parquet as pq  # the droid extra

    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        return {}
    table = pq.read_table(path)
    text = [c for c in table.column_names if c != "task_index"]
    if "task_index" not in table.column_names or not text:
        return {}
    return dict(zip(table["task_index"].to_pylist(), table[text[0]].to_pylist(), strict=True))


def _vectors(table, key: str, width: int) -> np.ndarray:
    """Column ``key`` (fixed-size list, list or scalar per row) as (rows, width) float64."""
    import pyarrow as pa  # the droid extra
    import pyarrow.compute as pc

    if key not in table.column_names:
        raise SkipEpisode("missing state", f"no column {key!r}")
    column = table[key].combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
        column = pc.list_flatten(column)
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    if values.size != table.num_rows * width:
        raise SkipEpisode(
            "bad state shape", f"{key}: {values.size} values for {table.num_rows} rows"
        )
    return values.reshape(table.num_rows, width)


class _DataFiles:
    """The data parquet files, the last one read kept in memory (episodes share files)."""

    def __init__(self, root: Path, template: str, columns: Sequence[str]):
        self.root, self.template, self.columns = root, template, columns
        self.path, self.table = None, None

    def episode(self, row: dict):
        import pyarrow.compute as pc  # the droid extra
        import pyarrow.parquet as pq

        path = self.root / self.template.format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
        )
        if path != self.path:
            if not path.exists():
                raise SkipEpisode("data file missing", str(path))
            present = set(pq.read_schema(path).names)
            self.table = pq.read_table(path, columns=[c for c in self.columns if c in present])
            self.path = path
        table = self.table
        table = table.filter(pc.equal(table["episode_index"], row["episode_index"]))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        if table.num_rows != row["length"]:
            raise SkipEpisode(
                "data rows differ from length", f"{table.num_rows} rows, length {row['length']}"
            )
        return table


def decode_span(path: Path, times: np.ndarray, to_timestamp: float, fps: float) -> np.ndarray:
    """Frames of the mp4 at ``path`` shown at ``times`` (ascending seconds in the file).

    Seeks to the keyframe before ``times[0]`` and decodes forward; each time gets the frame whose
    presentation time is within half a frame of it. Raises SkipEpisode when the file is missing
    or unreadable, when a time falls outside [.., to_timestamp) or when the video has no frame at
    a time (a short or truncated file). Returns (len(times), H, W, 3) uint8 RGB.
    """
    import av  # the droid extra

    tolerance = 0.5 / fps
    # A time at to_timestamp is the next episode's first frame in a shared file.
    if times[-1] > to_timestamp - tolerance:
        raise SkipEpisode("video span too short", f"{path}: {times[-1]:.3f} s >= {to_timestamp} s")
    if not path.exists():
        raise SkipEpisode("video missing", str(path))
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            start = times[0] - tolerance
            if start > 0:
                container.seek(int(start / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is None or frame.time < times[len(frames)] - tolerance:
                    continue
                if frame.time > times[len(frames)] + tolerance:
                    break  # a frame is missing at this time
                frames.append(frame.to_ndarray(format="rgb24"))
                if len(frames) == len(times):
                    break
    except (av.error.FFmpegError, OSError, IndexError) as exc:
        raise SkipEpisode("video unreadable", f"{path}: {exc}") from None
    if len(frames) < len(times):
        raise SkipEpisode("video frames missing", f"{path}: no frame at {times[len(frames)]:.3f} s")
    return np.stack(frames)


def _lerobot_cameras(info: dict, cameras: dict[str, str] | None) -> dict[str, str]:
    videos = {k for k, f in info["features"].items() if f.get("dtype") == "video"}
    if cameras is not None:
        missing = sorted(set(cameras.values()) - videos)
        if missing:
            raise ValueError(f"cameras: {missing} are not video features (have {sorted(videos)})")
        return dict(cameras)
    chosen = {}
    for name, keys in LEROBOT_CAMERAS.items():
        found = [k for k in keys if k in videos]
        if found:
            chosen[name] = found[0]
    if not chosen:
        raise ValueError(f"no DROID camera among the video features {sorted(videos)}")
    return chosen


def convert_lerobot_v3(
    root: str | Path,
    store_root: str | Path,
    preprocessing: Preprocessing = PAPER_PREPROCESSING,
    cameras: dict[str, str] | None = None,
    ee_pose_key: str = "observation.state.cartesian_position",
    gripper_key: str = "observation.state.gripper_position",
    progress: bool = True,
) -> dict:
    """Convert a LeRobotDataset v3.0 of DROID (``lerobot/droid_1.0.1``) into the episode store.

    Args:
        root: the dataset folder (``meta/``, ``data/``, ``videos/``).
        store_root: the episode store (created if needed); episodes already in it are left alone.
        preprocessing: the paper's rules (``fourdvla.data.trajectory``).
        cameras: {store camera name: video key}; default the DROID cameras found in info.json,
            named ``exterior_1``, ``exterior_2``, ``wrist``.
        ee_pose_key: (6,) end-effector pose column: xyz (m) then extrinsic xyz Euler angles (rad),
            robot base frame.
        gripper_key: (1,) gripper position column, 0 open .. 1 closed.
        progress: show a tqdm bar.

    The instruction is the first non-empty ``language_instruction`` of the episode's rows when
    that column exists, else the episode's first task (``tasks``, or ``meta/tasks.parquet``).
    Episodes are named ``lerobot_<episode_index:06d>``. Returns the report
    (``rgb_only.convert_items``); raises ValueError naming the file when info.json or the episode
    metadata is missing or unreadable.
    """
    root = Path(root)
    info = read_info(root)
    fps = float(info["fps"])
    chosen = _lerobot_cameras(info, cameras)
    rows = _episode_rows(root)
    columns = ("episode_index", "frame_index", "timestamp", "task_index", "language_instruction")
    data = _DataFiles(root, info["data_path"], (*columns, ee_pose_key, gripper_key))
    tasks: dict[int, str] | None = None

    def instruction(row: dict, table) -> str:
        nonlocal tasks
        text = None
        if "language_instruction" in table.column_names:
            text = first_text(table["language_instruction"].to_pylist())
        text = text or first_text(row.get("tasks") or [])
        if text is None and "task_index" in table.column_names:
            tasks = _task_names(root) if tasks is None else tasks
            text = first_text(tasks.get(i) for i in table["task_index"].to_pylist())
        if text is None:
            raise SkipEpisode("no instruction")
        return text

    def build(row: dict) -> Episode:
        table = data.episode(row)
        if "timestamp" in table.column_names:
            timestamps = table["timestamp"].to_numpy().astype(np.float64)
        else:
            timestamps = np.arange(table.num_rows) / fps
        pose, gripper = _vectors(table, ee_pose_key, 6), _vectors(table, gripper_key, 1)
        try:
            trajectory = Trajectory(pose, gripper, timestamps)
        except ValueError as exc:
            raise SkipEpisode("bad state", str(exc)) from None
        text = instruction(row, table)
        selection = select_or_skip(trajectory, preprocessing)
        frames = {}
        for name, key in chosen.items():
            try:
                chunk, file = row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"]
                start, end = row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"]
            except KeyError as exc:
                raise SkipEpisode("missing video metadata", str(exc)) from None
            path = root / info["video_path"].format(
                video_key=key, chunk_index=chunk, file_index=file
            )
            times = start + trajectory.timestamps[selection.steps]
            frames[name] = decode_span(path, times, end, fps)
        metadata = {
            "source": "lerobot v3",
            "control_hz": fps,
            "dataset": str(root),
            "episode_index": int(row["episode_index"]),
            "camera_keys": chosen,
        }
        return rgb_only_episode(text, trajectory, selection, frames, preprocessing, metadata)

    items = ((f"lerobot_{int(r['episode_index']):06d}", partial(build, r)) for r in rows)
    return convert_items(items, store_root, preprocessing, "lerobot v3", len(rows), progress)
