"""Probes of trained models: what a run's model reads, measured on its own training data.

Each probe is a module with a ``main(argv)``, run as ``fourdvla probe <name> ...`` (``fourdvla
probe --help`` lists them): frame tracking (does a 3D model read its robot frame from its
points?), the absolute clock (does an absolute temporal code act as a clock?), head fit (did a
head learn its training targets?), embedding scale (how large the spatial embedding grew),
adaptive keep (what adaptive pooling keeps of the history), history frames (which frames the
samplers pick; no model). Their results go under ``results/diagnostics/``.

``run_data`` rebuilds a run's training dataset from its recipe (``load_recipe`` of its
``recipe.json``: the view pool and the coordinate chaos as trained) and the store it trained on
(the run's ``machine.json`` names it), so a probe sees exactly the samples training saw.
"""

from __future__ import annotations

import json
from pathlib import Path

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.train.recipes import Recipe, load_recipe
from fourdvla.train.trainer import MACHINE_FILE

PROBES = (
    "frame_tracking",
    "absolute_clock",
    "head_fit",
    "embedding_scale",
    "adaptive_keep",
    "history_frames",
)


def run_recipe(run: Path) -> Recipe:
    """The recipe a run folder trained with."""
    return load_recipe(Path(run) / "recipe.json")


def run_store(run: Path, store: EpisodeStore | str | Path | None = None) -> EpisodeStore:
    """The episode store ``run`` trained on (``store`` overrides the one its ``machine.json``
    names: a run trained before it named one, or data moved since)."""
    if isinstance(store, EpisodeStore):
        return store
    if store is None:
        facts = Path(run) / MACHINE_FILE
        if not facts.exists() or "data" not in json.loads(facts.read_text()):
            raise ValueError(f"run: {run} does not name its data (no {MACHINE_FILE}); give --store")
        store = json.loads(facts.read_text())["data"]
    return EpisodeStore(store)


def run_data(run: Path, processor, store=None, chaos=None, augment: bool = False) -> EpisodeDataset:
    """The run's training samples for ``processor`` (its model's, whose action statistics
    normalise the targets): its view pool and its chaos (or ``chaos``: another frame draw),
    without the random crops unless ``augment``."""
    recipe = run_recipe(run)
    return EpisodeDataset(
        run_store(run, store),
        processor,
        augment=augment,
        seed=recipe.seed,
        view_pool=recipe.view_pool or None,
        chaos=recipe.chaos() if chaos is None else chaos,
    )
