"""DROID's RGB-only releases -> the episode store, with depth missing.

Two releases of DROID carry no depth and no camera calibration: LeRobot's port (LeRobotDataset
v3.0) and the TFDS / RLDS release. Both are converted with the paper's preprocessing
(``fourdvla.data.trajectory.select``) into episodes whose depth is all 0 (missing), so the model
skips the spatial (3D) embedding for every patch of these frames and learns from RGB alone.

Per episode the store gets, at the kept steps ``selection.steps``:

- ``actions``: ``selection.actions`` (base frame, metres and radians, gripper 0 open .. 1 closed);
- ``proprio``: (n, 7) float32, the end-effector pose (xyz m, extrinsic xyz Euler rad, robot base
  frame) then the gripper position;
- per camera (``exterior_1``, ``exterior_2``, ``wrist``): ``rgb`` resized to
  ``preprocessing.image_size``, ``depth`` all 0, ``K`` a placeholder pinhole of vertical field of
  view ``PLACEHOLDER_FOVY`` (never used: with no valid depth pixel nothing is back-projected) and
  ``cam_to_base`` the identity (also unused);
- ``metadata``: ``source``, ``calibration: "none"``, ``depth: "missing"``, the robot, the control
  rate and where the episode came from.

Layouts read (as LeRobot's and TFDS's own writers lay them out; the tests build miniatures):

LeRobotDataset v3.0
    ``meta/info.json`` (``codebase_version`` "v3.x", ``fps``, ``features``, ``data_path`` and
    ``video_path`` templates with ``chunk_index`` / ``file_index`` / ``video_key``);
    ``meta/episodes/chunk-*/file-*.parquet``, one row per episode: ``episode_index``, ``tasks``,
    ``length``, ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
    ``dataset_to_index`` and per video key ``videos/<key>/{chunk_index, file_index,
    from_timestamp, to_timestamp}``; ``meta/tasks.parquet``. Several episodes share one data
    parquet and one mp4 per camera: frame i of an episode is the frame of the mp4 shown at
    ``from_timestamp + timestamp_i`` (seconds), inside [from_timestamp, to_timestamp), which is how
    LeRobot itself queries its videos.
RLDS (TFDS)
    TFRecord shards (``<name>-<split>.tfrecord-NNNNN-of-MMMMM``), one ``tf.train.Example`` per
    episode with the step features flattened and concatenated over the T steps:
    ``steps/observation/cartesian_position`` (T*6 floats), ``steps/observation/gripper_position``
    (T), ``steps/observation/{exterior_image_1_left, exterior_image_2_left, wrist_image_left}``
    (T JPEG images), ``steps/language_instruction`` (+ ``_2``, ``_3``; T strings),
    ``steps/is_first`` (T ints), ``episode_metadata/file_path`` and
    ``episode_metadata/recording_folderpath``. TFDS stores every float as float32.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from fourdvla.data.store import Episode, EpisodeStore
from fourdvla.data.trajectory import Preprocessing, Selection, Trajectory, select
from fourdvla.geometry import intrinsics_from_fov, resize_rgb

REPORT_FILE = "rgb_only_report.json"
PAPER_PREPROCESSING = Preprocessing()  # the paper's rules, the default (frozen)
ROBOT = "franka_panda"
RLDS_CONTROL_HZ = 15.0  # DROID is recorded at 15 Hz; the RLDS release has no timestamps
# Placeholder vertical field of view (a ZED 2's nominal 70 degrees). Unused: depth is missing, so
# no pixel is ever lifted to 3D with this K.
PLACEHOLDER_FOVY = math.radians(70.0)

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
RLDS_CAMERAS = {
    "exterior_1": "steps/observation/exterior_image_1_left",
    "exterior_2": "steps/observation/exterior_image_2_left",
    "wrist": "steps/observation/wrist_image_left",
}
RLDS_POSE = "steps/observation/cartesian_position"
RLDS_GRIPPER = "steps/observation/gripper_position"
RLDS_INSTRUCTIONS = tuple(f"steps/language_instruction{suffix}" for suffix in ("", "_2", "_3"))


class SkipEpisode(ValueError):
    """An episode that cannot be converted; ``reason`` is a short category for the report."""

    def __init__(self, reason: str, detail: str | None = None):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# ---------------------------------------------------------------------------------------------
# Shared: preprocessing, episode assembly, the conversion loop and its report.


def _select(trajectory: Trajectory, preprocessing: Preprocessing) -> Selection:
    selection = select(trajectory, preprocessing)
    if selection.dropped is not None:
        raise SkipEpisode(selection.dropped)
    return selection


def rgb_only_episode(
    instruction: str,
    trajectory: Trajectory,
    selection: Selection,
    frames: dict[str, np.ndarray],
    preprocessing: Preprocessing,
    metadata: dict,
) -> Episode:
    """The stored episode: ``frames`` {camera: (n, H, W, 3) uint8} are the kept steps' images."""
    steps = selection.steps
    n = len(steps)
    cameras = {}
    for name, rgb in frames.items():
        if preprocessing.image_size is not None:
            rgb = resize_rgb(rgb, tuple(preprocessing.image_size))
        height, width = rgb.shape[1:3]
        K = intrinsics_from_fov(height, width, PLACEHOLDER_FOVY)
        cameras[name] = {
            "rgb": np.ascontiguousarray(rgb, dtype=np.uint8),
            "depth": np.zeros((n, height, width), np.float32),
            "K": np.repeat(K[None], n, axis=0),
            "cam_to_base": np.repeat(np.eye(4)[None], n, axis=0),
        }
    proprio = np.concatenate([trajectory.ee_pose[steps], trajectory.gripper[steps, None]], axis=1)
    metadata = {
        **metadata,
        "calibration": "none",
        "depth": "missing",
        "robot": ROBOT,
        "placeholder_fovy_deg": math.degrees(PLACEHOLDER_FOVY),
        "stationary_removed": selection.stationary_removed,
        "downsampled_away": selection.downsampled_away,
    }
    return Episode(
        instruction=instruction,
        actions=selection.actions,
        cameras=cameras,
        timestamps=trajectory.timestamps[steps],
        proprio=proprio.astype(np.float32),
        metadata=metadata,
    )


# A conversion item: the episode's name and a function that builds it (or raises SkipEpisode).
Item = tuple[str, Callable[[], Episode]]


def _convert(
    items: Iterable[Item],
    store_root: str | Path,
    preprocessing: Preprocessing,
    source: str,
    total: int | None,
    progress: bool,
) -> dict:
    """Write every item not yet in the store; a failing item is skipped with its reason.

    The report: ``written``, ``present`` (already in the store, not read again), ``skipped``
    (counts); ``reasons`` {reason: count}; ``stationary_removed`` and ``downsampled_away``
    (frames the rules removed from the written episodes); ``dropped_too_long``; ``episodes``,
    one row per episode: name, status (written / present / skipped), reason, detail.
    """
    from tqdm import tqdm

    store = EpisodeStore(store_root, create=True)
    rows, written = [], []
    for name, build in tqdm(items, total=total, desc=source, unit="episode", disable=not progress):
        if name in store:
            rows.append({"name": name, "status": "present", "reason": None})
            continue
        try:
            episode = build()
            store.write(name, episode)
        except Exception as exc:  # noqa: BLE001 - a bad episode is reported, the rest goes on
            reason = exc.reason if isinstance(exc, SkipEpisode) else type(exc).__name__
            rows.append({"name": name, "status": "skipped", "reason": reason, "detail": str(exc)})
            continue
        rows.append({"name": name, "status": "written", "reason": None, "steps": len(episode)})
        written.append(episode.metadata)
    status = Counter(r["status"] for r in rows)
    reasons = Counter(r["reason"] for r in rows if r["status"] == "skipped")
    too_long = (
        f"more than {preprocessing.max_actions} actions"
        if preprocessing.max_actions is not None
        else None
    )
    report = {
        "source": source,
        "written": status["written"],
        "present": status["present"],
        "skipped": status["skipped"],
        "reasons": dict(reasons),
        "stationary_removed": sum(m["stationary_removed"] for m in written),
        "downsampled_away": sum(m["downsampled_away"] for m in written),
        "dropped_too_long": reasons.get(too_long, 0),
        "episodes": rows,
    }
    (Path(store_root) / REPORT_FILE).write_text(json.dumps(report, indent=2))
    return report


# ---------------------------------------------------------------------------------------------
# LeRobotDataset v3.0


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
    import pyarrow.parquet as pq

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
    import pyarrow.parquet as pq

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
    import pyarrow as pa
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


def _first_text(values: Iterable) -> str | None:
    for value in values:
        if isinstance(value, bytes):
            value = value.decode("utf-8", errors="replace")
        if isinstance(value, str) and value.strip():
            return value.strip()
    return None


class _DataFiles:
    """The data parquet files, the last one read kept in memory (episodes share files)."""

    def __init__(self, root: Path, template: str, columns: Sequence[str]):
        self.root, self.template, self.columns = root, template, columns
        self.path, self.table = None, None

    def episode(self, row: dict):
        import pyarrow.compute as pc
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
    import av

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
    Episodes are named ``lerobot_<episode_index:06d>``. Returns the report (also written to
    ``<store_root>/rgb_only_report.json``); raises ValueError naming the file when info.json or
    the episode metadata is missing or unreadable.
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
            text = _first_text(table["language_instruction"].to_pylist())
        text = text or _first_text(row.get("tasks") or [])
        if text is None and "task_index" in table.column_names:
            tasks = _task_names(root) if tasks is None else tasks
            text = _first_text(tasks.get(i) for i in table["task_index"].to_pylist())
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
        selection = _select(trajectory, preprocessing)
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
    return _convert(items, store_root, preprocessing, "lerobot v3", len(rows), progress)


# ---------------------------------------------------------------------------------------------
# RLDS (TFDS TFRecords)


def _tfrecord():
    try:
        import tfrecord
    except ImportError:
        raise ImportError(
            "reading RLDS needs the tfrecord package: pip install 'fourdvla[rlds]'"
        ) from None
    return tfrecord


def tfrecord_files(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """The TFRecord files named, or found (any name containing ``.tfrecord``) in folders."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            files.extend(sorted(p for p in path.iterdir() if p.is_file() and ".tfrecord" in p.name))
        elif path.is_file():
            files.append(path)
        else:
            raise ValueError(f"{path}: no such file or folder")
    if not files:
        raise ValueError(f"{[str(p) for p in paths]}: no TFRecord files")
    return files


def _byte_list(value) -> list[bytes]:
    """A bytes feature as a list (the tfrecord reader returns a lone value as plain bytes)."""
    if value is None:
        return []
    if isinstance(value, bytes):
        return [value]
    return [bytes(v) for v in value]


def _sanitize(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "x"


def rlds_name(record: dict, path: Path, index: int) -> str:
    """``rlds_`` + episode_metadata/file_path without its scheme and ``.h5``, characters other
    than letters, digits, ``.``, ``_`` and ``-`` replaced by ``_`` (a hashed tail when very
    long); else ``rlds_<file name without .tfrecord>_<record index>``."""
    source = _first_text(_byte_list(record.get("episode_metadata/file_path")))
    source = source or _first_text(_byte_list(record.get("episode_metadata/recording_folderpath")))
    if not source:
        return f"rlds_{_sanitize(path.name.replace('.tfrecord', ''))}_{index:06d}"
    name = _sanitize(re.sub(r"^[a-z]+://|\.(h5|hdf5)$", "", source))
    if len(name) > 160:
        digest = hashlib.sha1(source.encode()).hexdigest()[:10]
        name = f"{name[-140:].lstrip('._-')}_{digest}"
    return f"rlds_{name}"


def _decode_images(images: list[bytes], where: str) -> np.ndarray:
    import cv2

    frames = []
    for i, data in enumerate(images):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SkipEpisode("image undecodable", f"{where} step {i}")
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    if len({f.shape for f in frames}) > 1:
        raise SkipEpisode("image sizes differ", where)
    return np.stack(frames)


def _rlds_episode(
    record: dict,
    path: Path,
    index: int,
    preprocessing: Preprocessing,
    control_hz: float,
    successes_only: bool = True,
) -> Episode:
    where = f"{path} record {index}"
    file_path = _first_text(_byte_list(record.get("episode_metadata/file_path"))) or ""
    if successes_only and "/failure/" in file_path:  # DROID files failures under <lab>/failure/
        raise SkipEpisode("a failed demonstration", f"{where}: {file_path}")
    for key in (RLDS_POSE, RLDS_GRIPPER, *RLDS_CAMERAS.values()):
        if key not in record:
            raise SkipEpisode("missing feature", f"{where}: {key}")
    pose = np.asarray(record[RLDS_POSE], dtype=np.float64).reshape(-1)
    gripper = np.asarray(record[RLDS_GRIPPER], dtype=np.float64).reshape(-1)
    steps = len(gripper)
    if pose.size != 6 * steps:
        raise SkipEpisode("bad state shape", f"{where}: {pose.size} pose values, {steps} steps")
    if "steps/is_first" in record and np.size(record["steps/is_first"]) != steps:
        raise SkipEpisode("bad state shape", f"{where}: is_first has a different step count")
    images = {name: _byte_list(record[key]) for name, key in RLDS_CAMERAS.items()}
    for name, frames in images.items():
        if len(frames) != steps:
            raise SkipEpisode("bad image count", f"{where}: {name} {len(frames)}, steps {steps}")
    text = None
    for key in RLDS_INSTRUCTIONS:
        text = text or _first_text(_byte_list(record.get(key)))
    if text is None:
        raise SkipEpisode("no instruction", where)
    try:
        trajectory = Trajectory(pose.reshape(steps, 6), gripper, np.arange(steps) / control_hz)
    except ValueError as exc:
        raise SkipEpisode("bad state", f"{where}: {exc}") from None
    selection = _select(trajectory, preprocessing)
    frames = {
        name: _decode_images([images[name][i] for i in selection.steps], f"{where} {name}")
        for name in RLDS_CAMERAS
    }
    metadata = {
        "source": "rlds",
        "control_hz": control_hz,
        "tfrecord": str(path),
        "record": index,
        "file_path": file_path or None,
        "recording_folderpath": _first_text(
            _byte_list(record.get("episode_metadata/recording_folderpath"))
        ),
    }
    return rgb_only_episode(text, trajectory, selection, frames, preprocessing, metadata)


def _rlds_items(
    files: list[Path], preprocessing: Preprocessing, control_hz: float, successes_only: bool
) -> Iterator[Item]:
    """(name, build) per record; a shard that cannot be read on gives one failing item."""
    tfrecord = _tfrecord()
    for path in files:
        count = 0
        try:
            for record in tfrecord.tfrecord_loader(str(path), None):
                build = partial(
                    _rlds_episode, record, path, count, preprocessing, control_hz, successes_only
                )
                yield rlds_name(record, path, count), build
                count += 1
        except Exception as exc:  # noqa: BLE001 - a corrupt shard is reported, the rest goes on
            error = SkipEpisode("tfrecord unreadable", f"{path} after {count} records: {exc}")
            name = f"rlds_{_sanitize(path.name.replace('.tfrecord', ''))}_unreadable"
            yield name, partial(_raise, error)


def _raise(error: Exception):
    raise error


def convert_rlds(
    paths: str | Path | Sequence[str | Path],
    store_root: str | Path,
    preprocessing: Preprocessing = PAPER_PREPROCESSING,
    progress: bool = True,
    control_hz: float = RLDS_CONTROL_HZ,
    successes_only: bool = True,
) -> dict:
    """Convert DROID's RLDS release (TFRecord shards) into the episode store.

    Args:
        paths: TFRecord files, or folders of them.
        store_root: the episode store (created if needed); episodes already in it are left alone.
        preprocessing: the paper's rules (``fourdvla.data.trajectory``).
        progress: show a tqdm bar.
        control_hz: the recording rate, for the timestamps (step i is at i / control_hz seconds).
        successes_only: skip episodes whose ``file_path`` is under a ``failure`` folder (the
            paper pretrains on DROID's successful trajectories).

    ``steps/observation/cartesian_position`` is the end-effector pose (xyz m, extrinsic xyz Euler
    rad, robot base frame), ``gripper_position`` 0 open .. 1 closed; the instruction is the first
    non-empty of ``language_instruction``, ``_2``, ``_3``. Names: see ``rlds_name``. Returns the
    report (also written to ``<store_root>/rgb_only_report.json``). Needs the ``tfrecord``
    package (``pip install 'fourdvla[rlds]'``).
    """
    _tfrecord()
    files = tfrecord_files(paths)
    items = _rlds_items(files, preprocessing, control_hz, successes_only)
    return _convert(items, store_root, preprocessing, "rlds", None, progress)
