"""What a resumed run reads back: the checkpoint to resume from, verified before anything loads
it, and the metrics logged up to it.

A checkpoint is written whole or not at all (``trainer``), but its files can still be damaged
later (a disk error, a copy cut short, a hand-edited ``latest``), and the libraries that load
them fail with their own errors, or not at all. So before a resume every file of the checkpoint
that can be checked cheaply is: ``trainer_state.json`` and every JSON file parse,
``*.safetensors`` hold exactly the bytes their header declares, and torch's files (``*.bin``,
``*.pt``, ``*.pth``, ``*.pkl``: zip archives since PyTorch 1.6) have their central directory and
every member within the file (a truncated archive loses its end). Other files (FSDP's sharded
``.distcp``) are left to their loader. The checkpoint ``latest`` names is taken if it passes;
else the newest one that does, each skipped one logged with why. ``latest`` is a folder name in
``checkpoints/``: a path (``../../runA/checkpoints/step_0000003``) or a link leading out of the
run is never followed, so a resume never continues another run.
"""

from __future__ import annotations

import json
import logging
import re
import struct
import zipfile
from pathlib import Path

from fourdvla.train.checkpoints import CHECKPOINTS, LATEST, STATE_FILE

STEP_FOLDER = re.compile(r"step_(\d+)")
TORCH_SUFFIXES = {".bin", ".pt", ".pth", ".pkl"}
STATE_KEYS = ("step", "epoch", "batch_in_epoch")

log = logging.getLogger(__name__)


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint of run ``out`` to resume from: ``latest``'s if it is complete, else the
    newest complete one in ``out/checkpoints`` (by step); None when there is none."""
    root = Path(out) / CHECKPOINTS
    if not root.is_dir():
        return None
    candidates = sorted(
        (p for p in root.iterdir() if STEP_FOLDER.fullmatch(p.name)),
        key=lambda p: int(STEP_FOLDER.fullmatch(p.name)[1]),
        reverse=True,
    )
    named = _named_by_latest(root)
    if named is not None:
        candidates = [named, *(p for p in candidates if p != named)]
    for path in candidates:
        problem = checkpoint_problem(path, root)
        if problem is None:
            return path
        log.warning("resume: skipped checkpoint %s: %s", path, problem)
    return None


def _named_by_latest(root: Path) -> Path | None:
    """The folder ``root/latest`` names, if it names one of ``root``'s folders at all."""
    pointer = root / LATEST
    try:
        name = pointer.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError):  # missing, or not text
        return None
    if not STEP_FOLDER.fullmatch(name):
        log.warning(
            "resume: %s names %r, not a checkpoint of this run: not followed", pointer, name
        )
        return None
    return root / name


def checkpoint_problem(path: Path, root: Path) -> str | None:
    """What makes checkpoint folder ``path`` (in ``root``) unfit to resume from, or None."""
    if not path.is_dir():
        return "missing (deleted, or never completed)"
    if path.resolve().parent != root.resolve():
        return f"leads outside the run's {CHECKPOINTS}/ (to {path.resolve()})"
    problem = _state_problem(path / STATE_FILE)
    if problem:
        return f"{STATE_FILE}: {problem}"
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        problem = file_problem(file)
        if problem:
            return f"{file.relative_to(path)}: {problem}"
    return None


def _state_problem(path: Path) -> str | None:
    try:
        state = json.loads(path.read_bytes())
    except FileNotFoundError:
        return "missing"
    except (ValueError, OSError) as exc:  # empty, torn, not UTF-8
        return f"not a JSON record ({type(exc).__name__})"
    if not isinstance(state, dict) or not all(
        isinstance(state.get(key), int) and state[key] >= 0 for key in STATE_KEYS
    ):
        return f"not a trainer state (needs counts {', '.join(STATE_KEYS)})"
    return None


def file_problem(path: Path) -> str | None:
    """Why one checkpoint file is damaged, for the kinds that can be checked cheaply."""
    try:
        if path.suffix == ".safetensors":
            return _safetensors_problem(path)
        if path.suffix in TORCH_SUFFIXES:
            return _zip_problem(path)
        if path.suffix == ".json":
            json.loads(path.read_bytes())
    except (ValueError, OSError) as exc:
        return f"unreadable ({type(exc).__name__}: {exc})"[:300]
    return None


def _safetensors_problem(path: Path) -> str | None:
    """A safetensors file: an 8-byte header length, a JSON header of tensors with their byte
    ranges, the data; truncated, it is shorter than the ranges say."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            return f"truncated ({size} bytes)"
        (length,) = struct.unpack("<Q", head)
        if 8 + length > size:
            return f"truncated: a header of {length} bytes in a file of {size}"
        header = json.loads(f.read(length))
    ends = [t["data_offsets"][1] for k, t in header.items() if k != "__metadata__"]
    needed = 8 + length + max(ends, default=0)
    if needed != size:
        cut = "truncated: " if size < needed else ""
        return f"{cut}holds {size} bytes, its header declares {needed}"
    return None


def _zip_problem(path: Path) -> str | None:
    """A torch file (a zip archive): its central directory, at the end, must be there, and every
    member inside the file."""
    size = path.stat().st_size
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except zipfile.BadZipFile as exc:
        return f"truncated or not a torch file ({exc})"
    ends = [m.header_offset + m.compress_size for m in members]
    if not members or max(ends) > size:
        return f"truncated: its members need {max(ends, default=0)} bytes, the file has {size}"
    return None


def kept_metrics(path: Path, step: int) -> list[str]:
    """The lines of ``metrics.jsonl`` at ``path`` up to ``step`` (the checkpoint resumed from),
    without a last line a kill cut short (logged); ValueError naming any other line that is not
    a record. Read as bytes: a torn line may end inside a UTF-8 character."""
    lines = path.read_bytes().split(b"\n") if path.exists() else []
    while lines and not lines[-1]:
        lines.pop()
    kept = []
    for number, raw in enumerate(lines, start=1):
        if not raw:
            continue
        try:
            line = raw.decode("utf-8")
            if json.loads(line)["step"] <= step:
                kept.append(line)
        except (ValueError, TypeError, KeyError):
            if number < len(lines):  # only the last line can be cut by a kill
                text = raw[:80].decode("utf-8", errors="replace")
                raise ValueError(f"{path}:{number}: not a metrics record: {text!r}") from None
            log.warning("%s: skipped its torn last line (%d characters)", path, len(raw))
    return kept
