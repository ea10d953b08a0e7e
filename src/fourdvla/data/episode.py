"""The episode file format (``fourdvla.episode/1``): one episode in one HDF5 file, its in-memory
form (``Episode``), its checks, its reader and its atomic writer. See ``docs/data-format.md`` for
the layout and the reasons behind it.

Actions are (T, 7) in the robot base frame; depth is metric z-depth, float32 metres in memory and
uint16 millimetres on disk (0 = missing, error <= 0.5 mm, up to 65.535 m); K is in pixels of its
image; ``cam_to_base`` is the (4, 4) camera-to-robot-base transform (OpenCV camera axes). An
episode is written to ``<name>.h5.partial`` and renamed when complete, so a reader never takes an
interrupted episode for a whole one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fourdvla.data.hdf5_checks import (
    RefusedFile,
    check_self_contained,
    declared_shape,
    text_attribute,
)
from fourdvla.durable import replace_file
from fourdvla.geometry import ROTATION_FORMATS
from fourdvla.observation import ACTION_DIM, validate_calibration
from fourdvla.sampling import THUMBNAIL_SIZE, thumbnail_phi

EPISODE_FORMAT = "fourdvla.episode/1"
DEPTH_UNITS_PER_METRE = 1000  # depth is stored as uint16 millimetres: error <= 0.5 mm
DEPTH_MAX = np.iinfo(np.uint16).max / DEPTH_UNITS_PER_METRE  # 65.535 m; beyond = missing
PHI_WIDTH = 3 * THUMBNAIL_SIZE**2  # thumbnail_phi's features per frame


class EpisodeError(ValueError):
    """An episode that breaks the format; the message names the file and the field."""


@dataclass
class Episode:
    """One episode in memory. T steps; every per-step array has T rows.

    Attributes:
        instruction: the language instruction.
        actions: (T, 7) float32 project actions (base frame; gripper 0 open, 1 closed).
        cameras: {name: {"rgb": (T, H, W, 3) uint8, "depth": (T, H, W) float32 metres
            (0 = missing), "K": (T, 3, 3), "cam_to_base": (T, 4, 4)}}.
        timestamps: (T,) float64 seconds from the episode start.
        proprio: optional (T, D) float32 proprioception.
        metadata: JSON-serialisable facts about the episode (source, robot, suite, task,
            success, control_hz, ...).
        extras: other per-episode arrays kept alongside (e.g. simulator "states", "model_xml").
    """

    instruction: str
    actions: np.ndarray
    cameras: dict[str, dict[str, np.ndarray]]
    timestamps: np.ndarray
    proprio: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)

    def validate(self, where: str = "episode") -> None:
        """Raise EpisodeError naming the field if anything is inconsistent."""
        if not isinstance(self.instruction, str) or not self.instruction.strip():
            raise EpisodeError(f"{where}: instruction must be a non-empty string")
        actions = np.asarray(self.actions)
        if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or len(actions) == 0:
            raise EpisodeError(
                f"{where}: actions must have shape (T, {ACTION_DIM}), got {actions.shape}"
            )
        if not np.isfinite(actions).all():
            raise EpisodeError(f"{where}: actions must be finite")
        steps = len(actions)
        per_step = {"timestamps": self.timestamps}
        if self.proprio is not None:
            per_step["proprio"] = self.proprio
        for key, value in per_step.items():
            value = np.asarray(value)
            if len(value) != steps:
                raise EpisodeError(f"{where}: {key} has {len(value)} steps, actions {steps}")
            if not np.issubdtype(value.dtype, np.number) or not np.isfinite(value).all():
                raise EpisodeError(f"{where}: {key} must be finite numbers")
        if np.asarray(self.timestamps).ndim != 1:
            raise EpisodeError(f"{where}: timestamps must have shape (T,)")
        try:
            json.dumps(self.metadata)
        except (TypeError, ValueError) as exc:
            raise EpisodeError(f"{where}: metadata must be JSON-serialisable ({exc})") from None
        if not isinstance(self.metadata, dict):
            raise EpisodeError(f"{where}: metadata must be a dict")
        rotation = self.metadata.get("action_rotation")  # optional: older data lacks it
        if "action_rotation" in self.metadata and rotation not in ROTATION_FORMATS:
            raise EpisodeError(
                f"{where}: metadata action_rotation {rotation!r} is not one of {ROTATION_FORMATS}"
            )
        if not self.cameras:
            raise EpisodeError(f"{where}: no cameras")
        for name, cam in self.cameras.items():
            field_ = f"{where}: cameras/{name}"
            for key in ("rgb", "depth", "K", "cam_to_base"):
                if key not in cam:
                    missing = "calibration" if key in ("K", "cam_to_base") else "frames"
                    raise EpisodeError(f"{field_}/{key}: missing ({missing})")
                if len(cam[key]) != steps:
                    raise EpisodeError(
                        f"{field_}/{key}: {len(cam[key])} steps, actions have {steps}"
                    )
            rgb, depth = np.asarray(cam["rgb"]), np.asarray(cam["depth"])
            if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
                raise EpisodeError(f"{field_}/rgb: must be (T, H, W, 3) uint8, got {rgb.shape}")
            if depth.shape != rgb.shape[:3]:
                raise EpisodeError(
                    f"{field_}/depth: shape {depth.shape} does not match rgb {rgb.shape[:3]}"
                )
            try:
                validate_calibration(
                    cam["K"], cam["cam_to_base"], (f"{field_}/K", f"{field_}/cam_to_base"), steps
                )
            except ValueError as exc:
                raise EpisodeError(str(exc)) from None


def encode_depth(depth: np.ndarray) -> np.ndarray:
    """Metres (0 / non-finite = missing) -> uint16 millimetres (0 = missing)."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d < DEPTH_MAX)
    return np.where(ok, np.round(d * DEPTH_UNITS_PER_METRE), 0).astype(np.uint16)


def decode_depth(stored: np.ndarray) -> np.ndarray:
    """uint16 millimetres -> float32 metres (0 = missing)."""
    return (np.asarray(stored, dtype=np.float32) / DEPTH_UNITS_PER_METRE).astype(np.float32)


class EpisodeReader:
    """Random access into one stored episode (the file stays open; one reader per process).

    Opening it checks the whole file but its images: it holds its own data only, every array has
    a row per step, the shape and plain dtype the format gives it, and the per-episode arrays
    (actions, timestamps, state, K, cam_to_base) are finite and in the contract's ranges, so an
    episode either fails here, with its reason, or never mid-training."""

    def __init__(self, path: str | Path):
        import h5py  # the sim, droid, rlds and train extras

        self.path = Path(path)
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise EpisodeError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        try:
            self._read_header()
        except BaseException:
            self._file.close()
            raise

    def _read_header(self) -> None:
        """Check the file before reading anything big, then read its per-episode arrays."""
        f = self._file
        found = text_attribute(f, "format")
        if found != EPISODE_FORMAT:
            raise EpisodeError(f"{self.path}: not a fourdvla episode (format {found!r})")
        # From the file's own declarations: nothing is read before they agree.
        try:  # an episode from elsewhere may point outside itself or declare what it lacks
            check_self_contained(f)
            self._check_declarations()
        except RefusedFile as exc:
            raise EpisodeError(f"{self.path}: refused: {exc}") from None
        if not self.cameras:
            raise EpisodeError(f"{self.path}: truncated or incomplete (no cameras)")
        self.instruction = text_attribute(f, "instruction")
        try:
            self.metadata = json.loads(text_attribute(f, "metadata") or "")
        except (ValueError, RecursionError):  # not JSON, or nested past the parser's depth
            self.metadata = None
        if self.instruction is None or not isinstance(self.metadata, dict):
            raise EpisodeError(f"{self.path}: attribute instruction or metadata missing or bad")
        try:
            self._read_checked()
        except OSError as exc:
            raise EpisodeError(f"{self.path}: truncated or incomplete ({exc})") from None

    def _check_declarations(self) -> None:
        """Every array's declared shape and dtype (RefusedFile), read from the file's headers:
        the widths and types a reader allocates for and computes with."""
        f = self._file
        steps = declared_shape(f, "actions", (ACTION_DIM,), dtype="f")[0]
        declared_shape(f, "timestamps", (), steps, dtype="fiu")
        if "proprio" in f:
            declared_shape(f, "proprio", (None,), steps, dtype="f")
        self.cameras = sorted(f["cameras"]) if hasattr(f.get("cameras"), "keys") else []
        for name in self.cameras:
            rgb = declared_shape(f, f"cameras/{name}/rgb", (None, None, 3), steps, dtype="u1")
            trailing = {
                "depth": (rgb[1:3], "u2"),
                "K": ((3, 3), "f"),
                "cam_to_base": ((4, 4), "f"),
                "phi": ((PHI_WIDTH,), "f"),  # a wider one would only inflate memory
            }
            for key, (shape, dtype) in trailing.items():
                declared_shape(f, f"cameras/{name}/{key}", shape, steps, dtype)

    def _read_checked(self) -> None:
        """Read the per-episode arrays (actions, timestamps, calibration) and check their values
        as ``Episode.validate`` does: finite, pinhole K, rigid poses in physical ranges. Images,
        depth (integers) and phi (it only steers the history sampler) are read when asked."""
        f = self._file
        self.actions = f["actions"][:]
        self.timestamps = f["timestamps"][:]
        for key, values in (("actions", self.actions), ("timestamps", self.timestamps)):
            if not np.isfinite(values).all():
                raise EpisodeError(f"{self.path}: {key} must be finite")
        if "proprio" in f and not np.isfinite(f["proprio"][:]).all():
            raise EpisodeError(f"{self.path}: proprio must be finite")
        self._calibration = {}
        self._images = {}
        for name in self.cameras:
            g = f[f"cameras/{name}"]
            fields = (f"{self.path}: cameras/{name}/K", f"{self.path}: cameras/{name}/cam_to_base")
            try:
                self._calibration[name] = validate_calibration(
                    g["K"][:], g["cam_to_base"][:], fields, len(self.actions)
                )
            except ValueError as exc:
                raise EpisodeError(str(exc)) from None

    def __len__(self) -> int:
        return len(self.actions)

    def frame(self, camera: str, t: int) -> dict[str, np.ndarray]:
        """Camera ``camera`` at step ``t`` in the observation contract's form."""
        if camera not in self._images:  # h5py's path lookup costs as much as a small read
            g = self._file[f"cameras/{camera}"]
            self._images[camera] = g["rgb"], g["depth"]
        rgb, depth = self._images[camera]
        K, pose = self._calibration[camera]
        return {
            "rgb": rgb[t],
            "depth": decode_depth(depth[t]),
            "K": K[t].copy(),
            "cam_to_base": pose[t].copy(),
        }

    def phi(self, camera: str) -> np.ndarray:
        """(T, d) memory-bank-sampling features of ``camera``, computed when written."""
        return self._file[f"cameras/{camera}/phi"][:]

    def proprio(self) -> np.ndarray | None:
        return self._file["proprio"][:] if "proprio" in self._file else None

    def image_size(self, camera: str) -> tuple[int, int]:
        return tuple(self._file[f"cameras/{camera}/rgb"].shape[1:3])

    def extra(self, key: str) -> np.ndarray:
        return self._file[f"extras/{key}"][()]

    def load(self) -> Episode:
        """The whole episode in memory."""
        cams = {}
        for name in self.cameras:
            g = self._file[f"cameras/{name}"]
            K, pose = self._calibration[name]
            cams[name] = {
                "rgb": g["rgb"][:],
                "depth": decode_depth(g["depth"][:]),
                "K": K.copy(),
                "cam_to_base": pose.copy(),
            }
        extras = {k: self._file[f"extras/{k}"][()] for k in self._file.get("extras", {})}
        return Episode(
            self.instruction,
            self.actions,
            cams,
            self.timestamps,
            self.proprio(),
            self.metadata,
            extras,
        )

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_episode(path: str | Path, episode: Episode) -> int:
    """Validate and write one episode atomically. Returns its size in bytes."""
    path = Path(path)
    episode.validate(str(path))
    partial = path.with_name(path.name + ".partial")
    try:
        _write_h5(partial, episode)
        replace_file(partial, path)  # on disk before the rename, so the index never lies
    finally:
        partial.unlink(missing_ok=True)
    return path.stat().st_size


def _write_h5(path: Path, episode: Episode) -> None:
    import h5py  # the sim, droid, rlds and train extras

    with h5py.File(path, "w") as f:
        f.attrs["format"] = EPISODE_FORMAT
        f.attrs["instruction"] = episode.instruction
        f.attrs["metadata"] = json.dumps(episode.metadata)
        f.create_dataset("actions", data=np.asarray(episode.actions, dtype=np.float32))
        f.create_dataset("timestamps", data=np.asarray(episode.timestamps, dtype=np.float64))
        if episode.proprio is not None:
            f.create_dataset("proprio", data=np.asarray(episode.proprio, dtype=np.float32))
        for name, cam in episode.cameras.items():
            g = f.create_group(f"cameras/{name}")
            rgb = np.asarray(cam["rgb"])
            frame = (1, *rgb.shape[1:])
            g.create_dataset("rgb", data=rgb, chunks=frame, compression="gzip", compression_opts=4)
            g.create_dataset(
                "depth",
                data=encode_depth(cam["depth"]),
                chunks=frame[:3],
                compression="gzip",
                compression_opts=4,
                shuffle=True,
            )
            g.create_dataset("K", data=np.asarray(cam["K"], dtype=np.float64))
            g.create_dataset("cam_to_base", data=np.asarray(cam["cam_to_base"], np.float64))
            g.create_dataset("phi", data=thumbnail_phi(rgb))
        for key, value in episode.extras.items():
            f.create_dataset(f"extras/{key}", data=value)
