"""A raw DROID episode's recordings: its stereo videos (``recordings/MP4``) and, in a
processed release, its depth files (``recordings/depth``). See ``fourdvla.data.droid``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

# A camera serial as the release writes it (ZED serials are digits), so one read from an
# episode's metadata names a file in the episode's folder and never a path out of it.
SERIAL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


class DroidError(ValueError):
    """A raw episode that cannot be converted; the message is the reason."""


def check_serial(serial: str) -> str:
    """``serial`` if it is a plain camera serial (``SERIAL``), else DroidError."""
    if not isinstance(serial, str) or not SERIAL.fullmatch(serial):
        raise DroidError(f"camera serial {str(serial)[:80]!r} is not a plain serial")
    return serial


def read_frames(path: Path, steps: np.ndarray, total: int) -> np.ndarray:
    """Decode the frames ``steps`` (sorted indices) of a video of ``total`` frames: (n, H, W, 3)."""
    import av  # the droid extra

    wanted = set(int(s) for s in steps)
    frames, count = [], 0
    try:
        with av.open(str(path)) as container:
            for count, frame in enumerate(container.decode(video=0), start=1):
                if count - 1 in wanted:
                    frames.append(frame.to_ndarray(format="rgb24"))
    except (av.error.FFmpegError, OSError) as exc:
        raise DroidError(f"{path.name}: unreadable video ({exc})") from None
    if count != total:
        raise DroidError(f"{path.name}: {count} frames, trajectory has {total} steps")
    return np.stack(frames)


def stereo_frames(
    episode: Path, serial: str, steps: np.ndarray, total: int
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right images of the kept ``steps`` of an episode folder whose trajectory has
    ``total`` steps, (n, H, W, 3) each."""
    folder, serial = episode / "recordings" / "MP4", check_serial(serial)
    pair = folder / f"{serial}-stereo.mp4"
    if pair.exists():
        both = read_frames(pair, steps, total)
        if both.shape[2] % 2:
            raise DroidError(f"{pair.name}: odd width {both.shape[2]}, not two equal images")
        half = both.shape[2] // 2
        return both[:, :, :half], both[:, :, half:]
    left, right = folder / f"{serial}_left.mp4", folder / f"{serial}_right.mp4"
    if not (left.exists() and right.exists()):
        raise DroidError(f"no stereo recording for camera {serial}")
    left, right = read_frames(left, steps, total), read_frames(right, steps, total)
    if left.shape != right.shape:
        raise DroidError(
            f"stereo frames of unequal size for camera {serial}: {left.shape[1:3]} and "
            f"{right.shape[1:3]}"
        )
    return left, right


def depth_array(
    episode: Path, serial: str, steps: np.ndarray, total: int, size: tuple[int, int]
) -> np.ndarray | None:
    """Depth (n, H, W) metres of the kept ``steps`` from a processed release's file, or None
    when there is none."""
    import h5py  # the droid extra

    path = episode / "recordings" / "depth" / f"{check_serial(serial)}.h5"
    if not path.exists():
        return None
    try:
        with h5py.File(path, "r") as f:
            data = f["depth"]
            if len(data) != total or tuple(data.shape[1:]) != tuple(size):
                raise DroidError(f"{path.name}: depth {data.shape} does not match the video")
            depth = data[np.asarray(steps)]
    except (OSError, KeyError) as exc:
        raise DroidError(f"{path.name}: unreadable depth ({exc})") from None
    if depth.dtype == np.uint16:
        depth = depth.astype(np.float32) / 1000.0
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
