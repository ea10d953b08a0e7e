"""The episode store: a folder of episodes (one HDF5 file each, ``fourdvla.data.episode``) with
an index and a cached action statistics file. See ``docs/data-format.md`` for the layout and the
reasons behind it.

Writes are atomic: an episode is written to ``<name>.h5.partial`` and renamed when complete, and
only then listed in ``index.jsonl``, so a reader never takes an interrupted episode for a whole
one and a re-run of a conversion skips what is already there (``name in store``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fourdvla.data.episode import Episode, EpisodeError, EpisodeReader, write_episode
from fourdvla.durable import fsync_dir, write_atomic
from fourdvla.normalize import ActionStatistics

STORE_FORMAT = "fourdvla.store/1"
INDEX_FILE = "index.jsonl"
STORE_FILE = "store.json"
STATS_FILE = "action_stats.json"


# A file name is at most 255 bytes on common file systems, and an episode's file while it is
# written is ``<name>.h5.partial``: longer names are refused before any path is formed.
MAX_NAME_BYTES = 200


def valid_name(name) -> bool:
    """Whether ``name`` can name an episode: a file name in ``episodes/``, never a path (no
    separator, no NUL) nor hidden (no leading dot, so neither ``.`` nor ``..``), of at most
    ``MAX_NAME_BYTES`` in UTF-8."""
    if not isinstance(name, str) or not name or name.startswith("."):
        return False
    try:
        size = len(name.encode())
    except UnicodeEncodeError:  # a lone surrogate names no file
        return False
    return size <= MAX_NAME_BYTES and not any(c in name for c in "/\\\0")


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
        """A reader of episode ``name`` (KeyError if the store has none); EpisodeError when the
        file fails its checks (``EpisodeReader``) or is not what the index says it is (steps,
        cameras, image sizes): the index is only a summary of the files."""
        if name not in self.index:
            raise KeyError(f"{self.root}: no episode {name!r}")
        reader = EpisodeReader(self.path(name))
        entry = self.index[name]
        found = {c: list(reader.image_size(c)) for c in reader.cameras}
        if entry["steps"] != len(reader) or entry["cameras"] != found:
            reader.close()
            raise EpisodeError(
                f"{self.path(name)}: the index says {entry['steps']} steps of cameras "
                f"{entry['cameras']}, the file holds {len(reader)} of {found}"
            )
        return reader

    def check(self, names: Sequence[str] | None = None) -> tuple[list[str], dict[str, str]]:
        """Open each episode of ``names`` (default: all): (those that pass, {name: why not})."""
        good, skipped = [], {}
        for name in self.names() if names is None else names:
            try:
                with self.open(name):
                    good.append(name)
            except EpisodeError as exc:
                skipped[name] = str(exc)
        return good, skipped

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
        """Summary of the episodes that pass their checks (``open``): episodes, steps, cameras
        and resolutions, size on disk, action ranges; ``skipped``: the others and why."""
        good, skipped = self.check()
        entries = [self.index[name] for name in good]
        cameras: dict[str, set] = {}
        for entry in entries:
            for cam, size in entry["cameras"].items():
                cameras.setdefault(cam, set()).add(tuple(size))
        summary = {
            "root": str(self.root),
            "episodes": len(entries),
            "steps": sum(e["steps"] for e in entries),
            "cameras": {c: sorted(s) for c, s in sorted(cameras.items())},
            "bytes": sum(e["bytes"] for e in entries),
            "skipped": skipped,
        }
        if entries:
            stats = self.action_statistics(good)
            summary["actions"] = {
                "min": stats.min,
                "max": stats.max,
                "q01": stats.q01,
                "q99": stats.q99,
            }
        return summary
