"""LeRobotDataset v3 -> the episode store: any v3 dataset, read as its layout says
(``fourdvla.data.lerobot_layout``: LeRobot's DROID port, the LIBERO datasets, or your own), from a
local folder or the Hugging Face Hub.

The layout read, as LeRobot's own writer lays it out (the tests build miniatures):
``meta/info.json`` (``codebase_version`` "v3.x", ``fps``, ``features``, ``data_path`` and
``video_path`` templates with ``chunk_index`` / ``file_index`` / ``video_key``);
``meta/episodes/chunk-*/file-*.parquet``, one row per episode: ``episode_index``, ``tasks``,
``length``, ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
``dataset_to_index`` and per video key ``videos/<key>/{chunk_index, file_index, from_timestamp,
to_timestamp}``; ``meta/tasks.parquet``. Several episodes share one data parquet and one mp4 per
camera: frame i of an episode is the frame of the mp4 shown at ``from_timestamp + timestamp_i``
(seconds), inside [from_timestamp, to_timestamp), which is how LeRobot itself queries its videos.

A Hub dataset id (``org/name``) is read from huggingface_hub's cache (``snapshot_download``, which
downloads what the cache lacks unless ``HF_HUB_OFFLINE=1``): ``meta/`` first, then the data
files and only the videos the layout reads. pyarrow and av come with the ``droid`` extra; they
are imported where they are used, so the rest of the package runs without them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np

from fourdvla.calibration import load_calibration
from fourdvla.data.episode import Episode
from fourdvla.data.lerobot_layout import DROID, LeRobotLayout, calibration_facts, camera_arrays
from fourdvla.data.rgb_only import (
    PAPER_PREPROCESSING,
    SkipEpisode,
    convert_items,
    first_text,
    select_or_skip,
)
from fourdvla.data.trajectory import Preprocessing, Trajectory
from fourdvla.model.hub import resolve_snapshot

# With the dataset's own actions, every frame is kept and only the images are resized.
OWN_ACTIONS_PREPROCESSING = Preprocessing(
    image_size=None, remove_stationary=False, max_actions=None, downsample_to=None
)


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


def _vectors(table, key: str, width: int | None = None, what: str = "state") -> np.ndarray:
    """Column ``key`` (fixed-size list, list or scalar per row) as (rows, width) float64 (width
    None: whatever each row holds, the same for all)."""
    import pyarrow as pa  # the droid extra
    import pyarrow.compute as pc

    if key not in table.column_names:
        raise SkipEpisode(f"missing {what}", f"no column {key!r}")
    column = table[key].combine_chunks()
    while pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
        column = pc.list_flatten(column)  # nested lists: a (H, W) depth map per row
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    rows = max(table.num_rows, 1)
    width = width or values.size // rows
    if values.size != table.num_rows * width:
        raise SkipEpisode(
            f"bad {what} shape", f"{key}: {values.size} values for {table.num_rows} rows"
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


def decode_span(
    path: Path, times: np.ndarray, to_timestamp: float, fps: float, depth: bool = False
) -> np.ndarray:
    """Frames of the mp4 at ``path`` shown at ``times`` (ascending seconds in the file).

    Seeks to the keyframe before ``times[0]`` and decodes forward; each time gets the frame whose
    presentation time is within half a frame of it. Raises SkipEpisode when the file is missing
    or unreadable, when a time falls outside [.., to_timestamp) or when the video has no frame at
    a time (a short or truncated file). Returns (len(times), H, W, 3) uint8 RGB; with ``depth``
    a grayscale video's values as stored, (len(times), H, W) uint8 or uint16.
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
            form = _gray_format(path, stream.codec_context.pix_fmt) if depth else "rgb24"
            start = times[0] - tolerance
            if start > 0:
                container.seek(int(start / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is None or frame.time < times[len(frames)] - tolerance:
                    continue
                if frame.time > times[len(frames)] + tolerance:
                    break  # a frame is missing at this time
                frames.append(frame.to_ndarray(format=form))
                if len(frames) == len(times):
                    break
    except (av.error.FFmpegError, OSError, IndexError) as exc:
        raise SkipEpisode("video unreadable", f"{path}: {exc}") from None
    if len(frames) < len(times):
        raise SkipEpisode("video frames missing", f"{path}: no frame at {times[len(frames)]:.3f} s")
    return np.stack(frames)


def _gray_format(path: Path, pix_fmt: str | None) -> str:
    """The decode format that keeps a grayscale video's stored values (a depth feature)."""
    if pix_fmt in ("gray16le", "gray16be"):
        return "gray16le"
    if pix_fmt == "gray":
        return "gray"
    raise SkipEpisode("depth video not grayscale", f"{path}: pixel format {pix_fmt}")


def _prefix(template: str) -> str:
    """A path template's files as an fnmatch pattern: what precedes its first field, then *."""
    return template.split("{", 1)[0] + "*"


def dataset_folder(
    name: str | Path,
    layout: LeRobotLayout = DROID,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    token: str | bool | None = None,
) -> Path:
    """The folder of dataset ``name``: a local folder (a ``Path`` always is), or the cached
    snapshot of the Hub dataset of that id at ``revision`` (``model.hub.resolve_snapshot``):
    ``meta/`` first, then the data files and the videos of ``layout``'s cameras and depth only
    (DROID's are terabytes; a layout reads some of its cameras)."""
    hub = dict(what="dataset", repo_type="dataset", cache_dir=cache_dir, token=token)
    local = isinstance(name, Path) or Path(name).expanduser().is_dir()
    root = resolve_snapshot(name, revision=revision, allow_patterns=["meta/*"], **hub)
    if local:
        return root
    info = read_info(root)
    keys = [*layout.video_keys(info["features"]).values(), *layout.depth.values()]
    videos = [_prefix(info["video_path"].replace("{video_key}", key)) for key in keys]
    patterns = ["meta/*", _prefix(info["data_path"]), *videos]
    return resolve_snapshot(name, revision=revision, allow_patterns=patterns, **hub)


class _Episodes:
    """The store episode of each row of a dataset's episode metadata, as ``layout`` reads it."""

    def __init__(self, root: Path, info: dict, layout: LeRobotLayout, preprocessing, name: str):
        self.root, self.info, self.layout, self.name = root, info, layout, name
        self.preprocessing, self.fps = preprocessing, float(info["fps"])
        self.features = info["features"]
        self.calibration = load_calibration(layout.calibration) if layout.calibration else None
        self.cameras = layout.video_keys(self.features)
        layout.check(self.features, self.cameras, self.calibration)
        own = [layout.action, layout.state] if layout.action else []
        droid = [] if layout.action else [layout.ee_pose_key, layout.gripper_key]
        columns = (
            "episode_index",
            "frame_index",
            "timestamp",
            "task_index",
            "language_instruction",
        )
        depth = [k for k in layout.depth.values() if self.features[k].get("dtype") != "video"]
        self.data = _DataFiles(root, info["data_path"], (*columns, *own, *droid, *depth))
        self._tasks: dict[int, str] | None = None

    def instruction(self, row: dict, table) -> str:
        """The first non-empty ``language_instruction`` of the rows, else the episode's first
        task (``tasks``, or ``meta/tasks.parquet`` by ``task_index``)."""
        text = None
        if "language_instruction" in table.column_names:
            text = first_text(table["language_instruction"].to_pylist())
        text = text or first_text(row.get("tasks") or [])
        if text is None and "task_index" in table.column_names:
            self._tasks = _task_names(self.root) if self._tasks is None else self._tasks
            text = first_text(self._tasks.get(i) for i in table["task_index"].to_pylist())
        if text is None:
            raise SkipEpisode("no instruction")
        return text

    def _video(self, row: dict, key: str, times: np.ndarray, depth: bool = False) -> np.ndarray:
        try:
            chunk, file = row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"]
            start, end = row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"]
        except KeyError as exc:
            raise SkipEpisode("missing video metadata", str(exc)) from None
        template = self.info["video_path"]
        path = self.root / template.format(video_key=key, chunk_index=chunk, file_index=file)
        return decode_span(path, start + times, end, self.fps, depth)

    def _depth(self, row: dict, key: str, table, times: np.ndarray, steps) -> np.ndarray:
        """(n, H, W) float32 metres of depth feature ``key`` at the kept ``steps``."""
        feature = self.features[key]
        if feature.get("dtype") == "video":
            stored = self._video(row, key, times, depth=True)
        else:
            height, width = feature["shape"][:2]
            stored = _vectors(table, key, what="depth")[steps].reshape(-1, height, width)
        return (stored * self.layout.depth_unit_m).astype(np.float32)

    def cameras_at(self, row: dict, table, timestamps, steps, proprio) -> dict:
        """The episode's cameras at the kept ``steps`` (``lerobot_layout.camera_arrays``)."""
        layout, times = self.layout, timestamps[steps]
        frames = {n: layout.flip(self._video(row, k, times)) for n, k in self.cameras.items()}
        depths = {
            n: layout.flip(self._depth(row, k, table, times, steps))
            for n, k in layout.depth.items()
        }
        image_size = self.preprocessing.image_size
        return camera_arrays(frames, depths, self.calibration, proprio, image_size)

    def metadata(self, row: dict) -> dict:
        layout = self.layout
        return {
            "source": "lerobot v3",
            "control_hz": self.fps,
            "dataset": self.name,
            "episode_index": int(row["episode_index"]),
            "camera_keys": self.cameras,
            "robot": layout.robot,
            "action_units": layout.action_units,
            "action_rotation": layout.action_rotation,
            **({"image_flip": layout.image_flip} if layout.image_flip else {}),
            **calibration_facts(layout, self.calibration, self.cameras),
        }

    def __call__(self, row: dict) -> Episode:
        table = self.data.episode(row)
        if "timestamp" in table.column_names:
            timestamps = table["timestamp"].to_numpy().astype(np.float64)
        else:
            timestamps = np.arange(table.num_rows) / self.fps
        text = self.instruction(row, table)
        if self.layout.action:
            return self._own_actions(row, table, timestamps, text)
        return self._rebuilt_actions(row, table, timestamps, text)

    def _own_actions(self, row: dict, table, timestamps, text: str) -> Episode:
        layout = self.layout
        actions = _vectors(table, layout.action, 7, what="action").astype(np.float32)
        actions[:, 6] = layout.gripper(actions[:, 6])
        proprio = _vectors(table, layout.state).astype(np.float32) if layout.state else None
        steps = np.arange(table.num_rows)
        metadata = {
            **self.metadata(row),
            "action_key": layout.action,
            "gripper_range": list(layout.gripper_range),
            **({"state_key": layout.state} if layout.state else {}),
            "stationary_removed": 0,
            "downsampled_away": 0,
        }
        cameras = self.cameras_at(row, table, timestamps, steps, proprio)
        return Episode(text, actions, cameras, timestamps, proprio, metadata)

    def _rebuilt_actions(self, row: dict, table, timestamps, text: str) -> Episode:
        """DROID: actions from the pose by the paper's preprocessing (``trajectory.select``)."""
        layout = self.layout
        pose, gripper = (
            _vectors(table, layout.ee_pose_key, 6),
            _vectors(table, layout.gripper_key, 1),
        )
        try:
            trajectory = Trajectory(pose, gripper, timestamps)
        except ValueError as exc:
            raise SkipEpisode("bad state", str(exc)) from None
        selection = select_or_skip(trajectory, self.preprocessing)
        steps = selection.steps
        proprio = np.concatenate([trajectory.ee_pose[steps], trajectory.gripper[steps, None]], 1)
        metadata = {
            **self.metadata(row),
            "stationary_removed": selection.stationary_removed,
            "downsampled_away": selection.downsampled_away,
        }
        cameras = self.cameras_at(row, table, trajectory.timestamps, steps, proprio)
        return Episode(
            text,
            selection.actions,
            cameras,
            trajectory.timestamps[steps],
            proprio.astype(np.float32),
            metadata,
        )


def convert_lerobot_v3(
    root: str | Path,
    store_root: str | Path,
    preprocessing: Preprocessing | None = None,
    layout: LeRobotLayout = DROID,
    progress: bool = True,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
    token: str | bool | None = None,
) -> dict:
    """Convert a LeRobotDataset v3.0 into the episode store, as ``layout`` reads it.

    Args:
        root: the dataset folder (``meta/``, ``data/``, ``videos/``), or a Hub dataset id read
            through huggingface_hub's cache at ``revision`` (``cache_dir``, ``token``;
            ``dataset_folder``).
        store_root: the episode store (created if needed); episodes already in it are left alone.
        preprocessing: with the layout's own actions only ``image_size`` applies (None: every
            frame as it is); with the actions rebuilt from the pose (DROID) all of the paper's
            rules (``fourdvla.data.trajectory``; None: the paper's).
        layout: what to read and what it means (``fourdvla.data.lerobot_layout``; DROID's).
        progress: show a tqdm bar.

    The instruction is the first non-empty ``language_instruction`` of the episode's rows when
    that column exists, else the episode's first task (``tasks``, or ``meta/tasks.parquet``).
    Episodes are named ``lerobot_<episode_index:06d>``. Returns the report
    (``rgb_only.convert_items``); raises ValueError naming the file or the field when info.json,
    the episode metadata, the layout's columns or the cameras file are missing or unreadable.
    """
    folder = dataset_folder(root, layout, revision=revision, cache_dir=cache_dir, token=token)
    info = read_info(folder)
    if preprocessing is None:
        preprocessing = OWN_ACTIONS_PREPROCESSING if layout.action else PAPER_PREPROCESSING
    build = _Episodes(folder, info, layout, preprocessing, str(root))
    rows = _episode_rows(folder)
    items = ((f"lerobot_{int(r['episode_index']):06d}", partial(build, r)) for r in rows)
    return convert_items(items, store_root, preprocessing, "lerobot v3", len(rows), progress)
