"""What a run folder holds between two starts: ``recipe.json``, which a resumed run must match,
and ``checkpoints/``: ``step_<n>/`` folders, each complete once its ``trainer_state.json`` is in
it (the trainer writes it last, in a temporary folder renamed into place), ``latest`` naming the
newest, and the recipe's ``keep_last`` retention. Which checkpoint a resume takes, verified, is
``train.resume``'s."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

from fourdvla.durable import fsync_dir
from fourdvla.train.recipes import Recipe, recipe_changes

CHECKPOINTS = "checkpoints"
LATEST = "latest"
STATE_FILE = "trainer_state.json"

log = logging.getLogger(__name__)


def check_recipe(out: str | Path, recipe: Recipe, allow_changed: bool = False) -> None:
    """Refuse a run folder trained (or being trained) with another recipe: resuming it would mix
    two recipes in one model. ``allow_changed`` goes on with the new recipe, naming the changes."""
    path = Path(out) / "recipe.json"
    if not path.exists():
        return
    changes = recipe_changes(json.loads(path.read_text()), recipe)
    if changes and allow_changed:
        log.warning("out: %s goes on with a changed recipe: %s", out, ", ".join(changes))
    elif changes:
        raise ValueError(
            f"out: {out} was trained with another recipe: {', '.join(changes)}; use another "
            "--out, or --resume --allow-changed-config to go on with the new recipe"
        )


def complete_checkpoints(root: Path) -> dict[int, Path]:
    """The complete checkpoints in ``root`` (``checkpoints/``) by step."""
    found = {}
    for path in root.glob("step_*"):
        step = path.name.removeprefix("step_")
        if step.isdigit() and (path / STATE_FILE).exists():
            found[int(step)] = path
    return dict(sorted(found.items()))


def prune_checkpoints(root: Path, step: int, keep: int) -> list[Path]:
    """Delete the complete checkpoints of ``root`` older than the newest ``keep`` up to ``step``
    (the one just written, which ``latest`` names). Checkpoints past ``step`` are left: a run
    resumed from an earlier one writes them again. Each goes out of sight by a rename before it
    is removed, so a crash in between leaves no part of a checkpoint under its name (the next
    prune removes it). Returns the deleted checkpoints' paths."""
    for leftover in root.glob(".deleted_step_*"):
        shutil.rmtree(leftover, ignore_errors=True)
    done = [path for s, path in complete_checkpoints(root).items() if s <= step]
    deleted = done[: max(len(done) - keep, 0)]
    for path in deleted:
        hidden = path.with_name(f".deleted_{path.name}")
        os.replace(path, hidden)
        shutil.rmtree(hidden)
    if deleted:
        fsync_dir(root)
        log.info("deleted checkpoints %s (keep_last %d)", [p.name for p in deleted], keep)
    return deleted
