"""DROID's TFDS / RLDS release -> the episode store, with depth missing
(``fourdvla.data.rgb_only`` says what the episodes hold).

The layout read, as TFDS's writer lays it out (the tests build a miniature): TFRecord shards
(``<name>-<split>.tfrecord-NNNNN-of-MMMMM``), one ``tf.train.Example`` per episode with the step
features flattened and concatenated over the T steps: ``steps/observation/cartesian_position``
(T*6 floats), ``steps/observation/gripper_position`` (T),
``steps/observation/{exterior_image_1_left, exterior_image_2_left, wrist_image_left}`` (T JPEG
images), ``steps/language_instruction`` (+ ``_2``, ``_3``; T strings), ``steps/is_first`` (T
ints), ``episode_metadata/file_path`` and ``episode_metadata/recording_folderpath``. TFDS stores
every float as float32.

The shards are read with the ``tfrecord`` package (no TensorFlow) and the images decoded with
OpenCV, both from the ``rlds`` extra; they are imported where they are used.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from fourdvla.data.episode import Episode
from fourdvla.data.rgb_only import (
    PAPER_PREPROCESSING,
    Item,
    SkipEpisode,
    convert_items,
    first_text,
    rgb_only_episode,
    select_or_skip,
)
from fourdvla.data.trajectory import Preprocessing, Trajectory

RLDS_CONTROL_HZ = 15.0  # DROID is recorded at 15 Hz; the RLDS release has no timestamps
RLDS_CAMERAS = {
    "exterior_1": "steps/observation/exterior_image_1_left",
    "exterior_2": "steps/observation/exterior_image_2_left",
    "wrist": "steps/observation/wrist_image_left",
}
RLDS_POSE = "steps/observation/cartesian_position"
RLDS_GRIPPER = "steps/observation/gripper_position"
RLDS_INSTRUCTIONS = tuple(f"steps/language_instruction{suffix}" for suffix in ("", "_2", "_3"))


def _tfrecord():
    try:
        import tfrecord  # the rlds extra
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
    source = first_text(_byte_list(record.get("episode_metadata/file_path")))
    source = source or first_text(_byte_list(record.get("episode_metadata/recording_folderpath")))
    if not source:
        return f"rlds_{_sanitize(path.name.replace('.tfrecord', ''))}_{index:06d}"
    name = _sanitize(re.sub(r"^[a-z]+://|\.(h5|hdf5)$", "", source))
    if len(name) > 160:
        digest = hashlib.sha1(source.encode()).hexdigest()[:10]
        name = f"{name[-140:].lstrip('._-')}_{digest}"
    return f"rlds_{name}"


def _decode_images(images: list[bytes], where: str) -> np.ndarray:
    import cv2  # the rlds extra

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
    file_path = first_text(_byte_list(record.get("episode_metadata/file_path"))) or ""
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
        text = text or first_text(_byte_list(record.get(key)))
    if text is None:
        raise SkipEpisode("no instruction", where)
    try:
        trajectory = Trajectory(pose.reshape(steps, 6), gripper, np.arange(steps) / control_hz)
    except ValueError as exc:
        raise SkipEpisode("bad state", f"{where}: {exc}") from None
    selection = select_or_skip(trajectory, preprocessing)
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
        "recording_folderpath": first_text(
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
    report (``rgb_only.convert_items``). Needs the ``tfrecord`` package (``pip install
    'fourdvla[rlds]'``).
    """
    _tfrecord()
    files = tfrecord_files(paths)
    items = _rlds_items(files, preprocessing, control_hz, successes_only)
    return convert_items(items, store_root, preprocessing, "rlds", None, progress)
