"""The episode store: one HDF5 file per episode in a folder, with an index. See
``docs/data-format.md`` for the layout and the reasons behind it.

Writes are atomic: an episode is written to ``<name>.h5.partial`` and renamed when complete, and
only then listed in ``index.jsonl``, so a reader never takes an interrupted episode for a whole
one and a re-run of a conversion skips what is already there (``EpisodeStore.contains``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fourdvla.data.hdf5_checks import (
    RefusedFile,
    check_self_contained,
    declared_shape,
    text_attribute,
)
from fourdvla.durable import fsync_dir, replace_file, write_atomic
from fourdvla.geometry import ROTATION_FORMATS
from fourdvla.normalize import ActionStatistics
from fourdvla.observation import ACTION_DIM, validate_calibration
from fourdvla.sampling import thumbnail_phi

EPISODE_FORMAT = "fourdvla.episode/1"
STORE_FORMAT = "fourdvla.store/1"
INDEX_FILE = "index.jsonl"
STORE_FILE = "store.json"
STATS_FILE = "action_stats.json"
DEPTH_UNITS_PER_METRE = 1000  # depth is stored as uint16 millimetres: error <= 0.5 mm
DEPTH_MAX = np.iinfo(np.uint16).max / DEPTH_UNITS_PER_METRE  # 65.535 m; beyond = missing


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
    """Random access into one stored episode (the file stays open; one reader per process)."""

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
            steps = declared_shape(f, "actions", (ACTION_DIM,))[0]
            declared_shape(f, "timestamps", (), steps)
            if "proprio" in f:
                declared_shape(f, "proprio", None, steps)
            self.cameras = sorted(f["cameras"]) if hasattr(f.get("cameras"), "keys") else []
            for name in self.cameras:
                rgb = declared_shape(f, f"cameras/{name}/rgb", (None, None, 3), steps)
                trailing = {"depth": rgb[1:3], "K": (3, 3), "cam_to_base": (4, 4), "phi": (None,)}
                for key, shape in trailing.items():
                    declared_shape(f, f"cameras/{name}/{key}", shape, steps)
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
            self.actions = f["actions"][:]
            self.timestamps = f["timestamps"][:]
        except OSError as exc:
            raise EpisodeError(f"{self.path}: truncated or incomplete ({exc})") from None

    def __len__(self) -> int:
        return len(self.actions)

    def frame(self, camera: str, t: int) -> dict[str, np.ndarray]:
        """Camera ``camera`` at step ``t`` in the observation contract's form."""
        g = self._file[f"cameras/{camera}"]
        return {
            "rgb": g["rgb"][t],
            "depth": decode_depth(g["depth"][t]),
            "K": g["K"][t],
            "cam_to_base": g["cam_to_base"][t],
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
            cams[name] = {
                "rgb": g["rgb"][:],
                "depth": decode_depth(g["depth"][:]),
                "K": g["K"][:],
                "cam_to_base": g["cam_to_base"][:],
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


def valid_name(name) -> bool:
    """Whether ``name`` can name an episode: a file name in ``episodes/``, never a path (no
    separator, no NUL) nor hidden (no leading dot, so neither ``.`` nor ``..``)."""
    return (
        isinstance(name, str)
        and bool(name)
        and not name.startswith(".")
        and not any(c in name for c in "/\\\0")
    )


# What ``EpisodeStore._entry`` writes on each index line, and the types read back.
INDEX_FIELDS = {"name": str, "steps": int, "instruction": str, "cameras": dict, "bytes": int}


def _index_entry(entry, where: str) -> dict:
    """A parsed index line, checked: a JSON object with ``INDEX_FIELDS``, a valid name,
    counts >= 0 and [height, width] image sizes."""
    if not isinstance(entry, dict):
        raise EpisodeError(f"{where}: not an index entry (a JSON object)")
    wrong = [
        key
        for key, kind in INDEX_FIELDS.items()
        if not isinstance(entry.get(key), kind) or isinstance(entry.get(key), bool)
    ]
    if not wrong:
        sizes = entry["cameras"].values()
        if entry["steps"] < 0 or entry["bytes"] < 0:
            wrong.append("steps or bytes (negative)")
        if not all(isinstance(s, list) and len(s) == 2 and _counts(s) for s in sizes):
            wrong.append("cameras (not [height, width] sizes)")
    if wrong:
        raise EpisodeError(f"{where}: index entry with missing or malformed {', '.join(wrong)}")
    if not valid_name(entry["name"]):
        raise EpisodeError(f"{where}: {entry['name']!r} is not a valid episode name")
    return entry


def _counts(values) -> bool:
    return all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in values)


class EpisodeStore:
    """A folder of episodes: ``episodes/<name>.h5``, ``index.jsonl``, ``store.json`` and, once
    computed, ``action_stats.json``."""

    def __init__(self, root: str | Path, create: bool = False):
        self.root = Path(root)
        meta = self.root / STORE_FILE
        if not meta.exists():
            if not create:
                raise EpisodeError(f"{self.root}: not an episode store (no {STORE_FILE})")
            (self.root / "episodes").mkdir(parents=True, exist_ok=True)
            write_atomic(meta, json.dumps({"format": STORE_FORMAT}, indent=2))
        else:
            try:
                found = json.loads(meta.read_text()).get("format")
            except (ValueError, AttributeError):
                found = None
            if found != STORE_FORMAT:
                raise EpisodeError(f"{meta}: unknown store format")
        self.index = self._read_index()

    def path(self, name: str) -> Path:
        """The file of episode ``name``, always inside ``episodes/`` (EpisodeError otherwise)."""
        if not valid_name(name):
            raise EpisodeError(f"name: {name!r} is not a valid episode name")
        return self.root / "episodes" / f"{name}.h5"

    def _read_index(self) -> dict[str, dict]:
        """The index's entries whose files exist, then the episodes a crash left out of it, read
        from their files. Reading never writes: the next ``write`` lists those (``_unlisted``)."""
        entries: dict[str, dict] = {}
        index = self.root / INDEX_FILE
        lines = index.read_text().splitlines() if index.exists() else []
        for number, line in enumerate(lines, start=1):
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a crash: the file check below decides
                continue
            except RecursionError:  # nested past the parser's depth: no crash writes that
                raise EpisodeError(f"{index}:{number}: not an index entry (nested)") from None
            entry = _index_entry(entry, f"{index}:{number}")
            if self.path(entry["name"]).exists():
                entries[entry["name"]] = entry
        # Episodes renamed into place whose index line a crash prevented: read them back.
        self._unlisted: list[dict] = []
        for path in sorted((self.root / "episodes").glob("*.h5")):
            if path.stem in entries or not valid_name(path.stem):
                continue
            try:
                entries[path.stem] = self._entry(path.stem)
            except EpisodeError:
                continue
            self._unlisted.append(entries[path.stem])
        return entries

    def _entry(self, name: str) -> dict:
        with EpisodeReader(self.path(name)) as reader:
            return {
                "name": name,
                "steps": len(reader),
                "instruction": reader.instruction,
                "cameras": {c: list(reader.image_size(c)) for c in reader.cameras},
                "bytes": self.path(name).stat().st_size,
            }

    def _append_index(self, *entries: dict) -> None:
        path = self.root / INDEX_FILE
        created = not path.exists()
        with open(path, "a") as f:
            f.write("".join(json.dumps(entry) + "\n" for entry in entries))
            f.flush()
            os.fsync(f.fileno())
        if created:  # the new file's name is in the folder, which needs its own fsync
            fsync_dir(self.root)

    def names(self) -> list[str]:
        return sorted(self.index)

    def __len__(self) -> int:
        return len(self.index)

    def __contains__(self, name: str) -> bool:
        return name in self.index

    def write(self, name: str, episode: Episode) -> None:
        """Add an episode (atomically), and list the episodes a crash left out of the index;
        refuses names that are not ``valid_name``."""
        write_episode(self.path(name), episode)
        entry = self._entry(name)
        self._append_index(*self._unlisted, entry)
        self._unlisted = []
        self.index[name] = entry

    def open(self, name: str) -> EpisodeReader:
        if name not in self.index:
            raise KeyError(f"{self.root}: no episode {name!r}")
        return EpisodeReader(self.path(name))

    def __iter__(self) -> Iterator[Episode]:
        """Stream the episodes in name order, one in memory at a time."""
        for name in self.names():
            with self.open(name) as reader:
                yield reader.load()

    def action_statistics(self, names: Sequence[str] | None = None, recompute: bool = False):
        """q01 / q99 and the rest over every action of ``names`` (default: the whole store),
        cached in action_stats.json for as long as those episodes stay the same files."""
        names = self.names() if names is None else sorted(names)
        unknown = [n for n in names if n not in self.index]
        if unknown:
            raise KeyError(f"{self.root}: no episodes {unknown[:5]}")
        # Names, sizes and modification times: an added or rewritten episode changes the key.
        files = [(n, self.path(n).stat().st_size, self.path(n).stat().st_mtime_ns) for n in names]
        key = hashlib.sha256(json.dumps(files).encode()).hexdigest()
        path = self.root / STATS_FILE
        if path.exists() and not recompute:
            data = json.loads(path.read_text())
            if data.get("key") == key:
                return ActionStatistics(
                    **{k: (v if k == "count" else tuple(v)) for k, v in data["stats"].items()}
                )
        actions, skipped = [], {}
        for name in names:
            try:
                with self.open(name) as reader:
                    actions.append(reader.actions)
            except EpisodeError as exc:  # reported in the file, never mixed in
                skipped[name] = str(exc)
        if not actions:
            raise EpisodeError(f"{self.root}: no readable episode to compute statistics from")
        stats = ActionStatistics.from_actions(np.concatenate(actions))
        report = {"key": key, "episodes": len(names), "skipped": skipped, "stats": asdict(stats)}
        write_atomic(path, json.dumps(report, indent=2))  # several ranks may write it at once
        return stats

    def info(self) -> dict:
        """Summary: episodes, steps, cameras and resolutions, size on disk, action ranges."""
        cameras: dict[str, set] = {}
        for entry in self.index.values():
            for cam, size in entry["cameras"].items():
                cameras.setdefault(cam, set()).add(tuple(size))
        summary = {
            "root": str(self.root),
            "episodes": len(self),
            "steps": sum(e["steps"] for e in self.index.values()),
            "cameras": {c: sorted(s) for c, s in sorted(cameras.items())},
            "bytes": sum(e["bytes"] for e in self.index.values()),
        }
        if len(self):
            stats = self.action_statistics()
            summary["actions"] = {
                "min": stats.min,
                "max": stats.max,
                "q01": stats.q01,
                "q99": stats.q99,
            }
        return summary
