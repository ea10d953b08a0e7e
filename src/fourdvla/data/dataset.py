"""EpisodeDataset: training samples for FourDVLA from an episode store.

One sample is one step t of one episode, in the model's input form (``fourdvla.model.Sample``):

- the current frame of every configured view at the current resolution;
- history frames of the primary view at the history resolution, the offsets chosen by the
  model's sampler (memory bank sampling by default) over the window of frames t, t-1, ...,
  t-n+1, on phi features cached in the store (computed once when each episode was written);
- patch points and masks (from depth, K and cam_to_base), the offsets, the prompt;
- the normalised action targets a_t .. a_{t+chunk-1} (the last action repeats past the end).

What a sample holds comes from the model's config alone (``FourDVLAConfig.data_needs``, read
through the processor), so the data cannot be set up for another model than the one it feeds.

Augmentation (training only): OpenVLA's random crop, a box covering ``crop_area`` of the
image at a random place, then resized to the model's resolution; K is shifted with the crop so the
3D points stay right. One crop box per camera per sample, shared by that camera's history frames.
Without augmentation the processor takes the centre box, as at inference.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch

from fourdvla.data.store import EpisodeError, EpisodeReader, EpisodeStore
from fourdvla.geometry import crop_box
from fourdvla.model.processor import FourDVLAProcessor, Sample
from fourdvla.normalize import ActionNormalizer
from fourdvla.sampling import history_offsets

MAX_OPEN_FILES = 64


class EpisodeDataset(torch.utils.data.Dataset):
    """Samples for ``processor.config`` (its ``data_needs()``) from the episodes of ``store``.

    Args:
        store: an EpisodeStore or its folder.
        processor: the model's processor (config, tokenizer); its normalizer is used unless
            ``normalization`` is given.
        normalization: "bounds_q99" (fine-tuning, statistics of the episodes used) or "droid_scale"
            (pretraining); None keeps the processor's normalizer (or bounds_q99 if it has none).
        augment: random crops (training) or the centre crop of inference (evaluation).
        episodes: names to use (default all); seed: seeds the augmentation.

    Episodes that lack a configured view or fail to open are skipped and listed in
    ``self.skipped`` as (name, reason).
    """

    def __init__(
        self,
        store: EpisodeStore | str,
        processor: FourDVLAProcessor,
        normalization: str | None = None,
        augment: bool = False,
        episodes: Sequence[str] | None = None,
        seed: int = 0,
    ):
        self.store = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
        self.processor = processor
        self.needs = processor.config.data_needs()
        self.augment, self.seed = augment, seed
        self.skipped: list[tuple[str, str]] = []
        self.episodes: list[str] = []
        for name in episodes if episodes is not None else self.store.names():
            reason = self._check(name)
            if reason:
                self.skipped.append((name, reason))
            else:
                self.episodes.append(name)

        if normalization is not None or processor.normalizer is None:
            mode = normalization or "bounds_q99"
            if mode != "bounds_q99":
                self.normalizer = ActionNormalizer(mode)
            elif self.episodes:
                # Over exactly the episodes used: a held-out split stays out of the bounds.
                self.normalizer = ActionNormalizer(
                    mode, self.store.action_statistics(self.episodes)
                )
            else:  # nothing to normalise; the trainer reports why there is no episode
                self.normalizer = None
        else:
            self.normalizer = processor.normalizer
        lengths = [self.store.index[name]["steps"] for name in self.episodes]
        self._offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self._readers: OrderedDict[str, EpisodeReader] = OrderedDict()
        self._phi: dict[str, np.ndarray] = {}
        self._epoch = 0

    def _check(self, name: str) -> str | None:
        if name not in self.store:
            return "not in the store"
        missing = [v for v in self.needs.views if v not in self.store.index[name]["cameras"]]
        if missing:
            return f"no camera {missing}"
        try:
            EpisodeReader(self.store.path(name)).close()  # validates lengths and fields
        except EpisodeError as exc:
            return str(exc)
        return None

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def episode_indices(self, episode: int) -> range:
        """The sample indices of ``self.episodes[episode]``, one per step."""
        return range(int(self._offsets[episode]), int(self._offsets[episode + 1]))

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation's random draws per epoch (deterministic given the seed)."""
        self._epoch = epoch

    def locate(self, index: int) -> tuple[str, int]:
        """Sample index -> (episode name, step)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        episode = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return self.episodes[episode], int(index - self._offsets[episode])

    def _reader(self, name: str) -> EpisodeReader:
        # Opened lazily, so each DataLoader worker holds its own file handles.
        if name in self._readers:
            self._readers.move_to_end(name)
            return self._readers[name]
        if len(self._readers) >= MAX_OPEN_FILES:
            _, oldest = self._readers.popitem(last=False)
            oldest.close()
        self._readers[name] = self.store.open(name)
        return self._readers[name]

    def history_offsets(self, name: str, t: int) -> list[int]:
        """The kept offsets (0 first) for step t: the sampler over the cached phi of the window."""
        primary = self.needs.views[0]
        key = f"{name}/{primary}"
        if key not in self._phi:
            self._phi[key] = self._reader(name).phi(primary)
        return history_offsets(self.needs, self._phi[key][t::-1])

    def __getitem__(self, index: int) -> Sample:
        needs = self.needs
        name, t = self.locate(index)
        reader = self._reader(name)
        rng = np.random.default_rng([self.seed, self._epoch, index])
        boxes = {
            view: crop_box(*reader.image_size(view), needs.crop_area, rng) if self.augment else None
            for view in needs.views
        }
        current = [
            self.processor.view(reader.frame(v, t), needs.current_size, boxes[v])
            for v in needs.views
        ]
        offsets = self.history_offsets(name, t)
        primary = needs.views[0]
        history = [
            self.processor.view(reader.frame(primary, t - j), needs.history_size, boxes[primary])
            for j in offsets[1:]
        ]
        steps = np.minimum(t + np.arange(needs.chunk), len(reader) - 1)
        actions = self.normalizer.normalize(reader.actions[steps])
        return Sample(
            input_ids=self.processor.prompt_ids(reader.instruction, len(history)),
            current=current,
            history=history,
            history_offsets=offsets[1:],
            timestep=t,
            actions=torch.from_numpy(actions),
        )

    def collate(self, samples: list[Sample]):
        return self.processor.collate(samples)

    def __getstate__(self):
        # Open files do not cross process boundaries; each worker reopens its own.
        state = dict(self.__dict__)
        state["_readers"] = OrderedDict()
        return state
