"""The training data a recipe reads: an episode store (with its view pool and coordinate
chaos) or a sharded conversion streamed per process, checked against the model before any work,
and the action conventions its episodes record (for the model card)."""

from __future__ import annotations

import torch

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.shards import ShardStream, is_sharded
from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA
from fourdvla.train.recipes import Recipe


def check_dataset(dataset: EpisodeDataset, model: FourDVLA) -> None:
    """Fail before any work when the data cannot feed this model."""
    if not dataset.episodes:
        reasons = sorted({reason for _, reason in dataset.skipped}) or ["the store is empty"]
        raise ValueError(
            f"data: no usable episode for views {list(model.config.views)} in "
            f"{dataset.store.root}: {'; '.join(reasons)}"
        )


def make_loader(recipe: Recipe, data, model: FourDVLA, accelerator, micro_batch: int):
    """(dataset, loader, streaming) for an episode store or a sharded conversion."""
    if is_sharded(data):
        if recipe.view_pool or recipe.chaos() is not None:
            raise ValueError("view_pool and chaos: read from an episode store, not shards")
        # A sharded conversion (DROID): each process streams its own shards, so the loader is
        # per process and is not handed to accelerate (which would read and split one stream).
        dataset = ShardStream(
            data,
            model.processor,
            normalization=recipe.normalization,
            augment=recipe.augment,
            rank=accelerator.process_index,
            world_size=accelerator.num_processes,
            seed=recipe.seed,
            batch_size=micro_batch // accelerator.num_processes,
        )
        # The stream yields whole batches, so its length holds with any number of workers.
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=None, num_workers=recipe.num_workers
        )
        return dataset, loader, True
    dataset = EpisodeDataset(
        EpisodeStore(data),
        model.processor,
        normalization=recipe.normalization,
        augment=recipe.augment,
        seed=recipe.seed,
        view_pool=recipe.view_pool or None,
        chaos=recipe.chaos(),
    )
    check_dataset(dataset, model)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=micro_batch,
        shuffle=True,
        drop_last=True,
        num_workers=recipe.num_workers,
        collate_fn=dataset.collate,
        # Not persistent: workers restart each epoch and so see the epoch's augmentation seed.
    )
    return dataset, loader, False


def action_conventions(dataset) -> dict:
    """What the model card states of the actions (``action_units``, ``action_rotation``): the
    training episodes' own metadata, where every episode records the same value. A sharded
    conversion's stream is not opened for it (the card then says they were not recorded)."""
    if not isinstance(dataset, EpisodeDataset):
        return {}
    facts = {}
    for key in ("action_units", "action_rotation"):
        values = {dataset.metadata(name).get(key) for name in dataset.episodes}
        if len(values) == 1 and None not in values:
            facts[key] = values.pop()
    return facts
