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

A view pool (``view_pool``) feeds the primary view from any of several cameras: every camera of
the pool an episode has is a source of samples, renamed to the primary view, so one model trains
on many viewpoints (MV-Bench's training views). ``chaos`` moves the robot frame of each
(episode, camera) source at random (``fourdvla.data.chaos``, the appendix's coordinate-system
chaos): the labels and every camera pose of its samples follow, the images do not.

Augmentation (training only): OpenVLA's random crop, a box covering ``crop_area`` of the
image at a random place, then resized to the model's resolution; K is shifted with the crop so the
3D points stay right. One crop box per camera per sample, shared by that camera's history frames.
Without augmentation the processor takes the centre box, as at inference.
"""

from __future__ import annotations

import resource
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch

from fourdvla.data.chaos import FrameChaos
from fourdvla.data.episode import EpisodeError, EpisodeReader
from fourdvla.data.store import EpisodeStore
from fourdvla.geometry import crop_box
from fourdvla.model.processor import FourDVLAProcessor, Sample
from fourdvla.normalize import ActionNormalizer, ActionStatistics
from fourdvla.sampling import history_offsets


def max_open_files() -> int:
    """Readers one process keeps open: half its file-descriptor limit (a per-process limit, so
    each loader worker has its own), at most 1024. Enough to keep a pretraining corpus's every
    episode open: a reader evicted and reopened costs the file's header read and checks, about
    a tenth of the loading time with 64 readers over the 189 episodes of the pretraining corpus
    read in random order (``benchmarks/corpus_loader.py``)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return 1024
    return max(16, min(1024, soft // 2))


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
        view_pool: cameras any of which may be the primary view (default: the primary view's own
            name); each one an episode has is a source of samples.
        chaos: a random robot frame per (episode, camera) source (None: the data's own frame);
            needs the episodes' ``action_rotation`` metadata.
        open_files: episode files each process keeps open, least recently read closed first
            (default ``max_open_files()``).

    Episodes that lack a configured view (or every camera of the pool) or fail to open are
    skipped and listed in ``self.skipped`` as (name, reason). ``self.sources`` lists the
    (episode, camera) pairs samples come from, in sample order.
    """

    def __init__(
        self,
        store: EpisodeStore | str,
        processor: FourDVLAProcessor,
        normalization: str | None = None,
        augment: bool = False,
        episodes: Sequence[str] | None = None,
        seed: int = 0,
        view_pool: Sequence[str] | None = None,
        chaos: FrameChaos | None = None,
        open_files: int | None = None,
    ):
        self.store = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
        self.processor = processor
        self.needs = processor.config.data_needs()
        self.augment, self.seed = augment, seed
        if isinstance(view_pool, str):
            raise ValueError(f"view_pool: a sequence of camera names, got {view_pool!r}")
        self.view_pool = tuple(view_pool) if view_pool else self.needs.views[:1]
        if set(self.view_pool) & set(self.needs.views[1:]):
            raise ValueError(f"view_pool: {self.view_pool} overlaps the other views")
        if chaos is not None and self.needs.proprio:
            # Chaos moves the robot frame, and the state (poses in that frame) would have to move
            # with it: not done, so refused.
            raise ValueError("chaos: not supported for a model that reads the state (proprio)")
        self.chaos = chaos
        self._readers: OrderedDict[str, EpisodeReader] = OrderedDict()
        self._max_open = open_files or max_open_files()
        self.skipped: list[tuple[str, str]] = []
        self.episodes: list[str] = []
        self._metadata: dict[str, dict] = {}
        for name in episodes if episodes is not None else self.store.names():
            reason = self._check(name)
            if reason:
                self.skipped.append((name, reason))
            else:
                self.episodes.append(name)
        self.sources = [
            (name, camera)
            for name in self.episodes
            for camera in self.view_pool
            if camera in self.store.index[name]["cameras"]
        ]
        self._actions: dict[tuple[str, str], np.ndarray] = {}

        if normalization is not None or processor.normalizer is None:
            mode = normalization or "bounds_q99"
            if mode != "bounds_q99":
                self.normalizer = ActionNormalizer(mode)
            elif self.episodes and self.chaos is not None:  # over the labels as trained on
                actions = np.concatenate([self.actions(*source) for source in self.sources])
                self.normalizer = ActionNormalizer(mode, ActionStatistics.from_actions(actions))
            elif self.episodes:
                # Over exactly the episodes used: a held-out split stays out of the bounds.
                self.normalizer = ActionNormalizer(
                    mode, self.store.action_statistics(self.episodes)
                )
            else:  # nothing to normalise; the trainer reports why there is no episode
                self.normalizer = None
        else:
            self.normalizer = processor.normalizer
        lengths = [self.store.index[name]["steps"] for name, _ in self.sources]
        self._offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        # Sources of one episode are adjacent: its samples are one range.
        self._episode_starts = {}
        for i, (name, _) in enumerate(self.sources):
            self._episode_starts.setdefault(name, [i, i])[1] = i + 1
        self._phi: dict[str, np.ndarray] = {}
        self._epoch = 0

    def _check(self, name: str) -> str | None:
        if name not in self.store:
            return "not in the store"
        cameras = self.store.index[name]["cameras"]
        missing = [v for v in self.needs.views[1:] if v not in cameras]
        if not any(v in cameras for v in self.view_pool):
            missing.insert(0, self.view_pool[0] if len(self.view_pool) == 1 else self.view_pool)
        if missing:
            return f"no camera {missing}"
        try:
            with self.store.open(name) as reader:  # the file's checks, and the index's against it
                metadata = reader.metadata
                state = reader.proprio() if self.needs.proprio else None
        except EpisodeError as exc:
            return str(exc)
        dim = self.processor.config.proprio_dim
        if self.needs.proprio and (state is None or state.shape[1] != dim):
            found = "none" if state is None else f"{state.shape[1]} values"
            return f"the model reads a state of {dim} values (proprio_dim), the episode has {found}"
        if self.chaos is not None and metadata.get("action_rotation") is None:
            return "chaos needs the episode's action_rotation (metadata), which it lacks"
        self._metadata[name] = metadata
        return None

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def episode_indices(self, episode: int) -> range:
        """The sample indices of ``self.episodes[episode]``, one per step and source camera."""
        first, end = self._episode_starts[self.episodes[episode]]
        return range(int(self._offsets[first]), int(self._offsets[end]))

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation's random draws per epoch (deterministic given the seed)."""
        self._epoch = epoch

    def locate(self, index: int) -> tuple[str, int]:
        """Sample index -> (episode name, step)."""
        name, _, t = self.locate_source(index)
        return name, t

    def locate_source(self, index: int) -> tuple[str, str, int]:
        """Sample index -> (episode name, the camera feeding the primary view, step)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        source = int(np.searchsorted(self._offsets, index, side="right") - 1)
        name, camera = self.sources[source]
        return name, camera, int(index - self._offsets[source])

    def actions(self, name: str, camera: str) -> np.ndarray:
        """(T, 7) action labels of one source: the episode's, in the source's chaos frame."""
        key = (name, camera)
        if key not in self._actions:
            reader = self._reader(name)
            actions = reader.actions
            if self.chaos is not None:
                rotation = reader.metadata["action_rotation"]
                actions = self.chaos.actions(name, camera, actions, rotation)
            self._actions[key] = actions
        return self._actions[key]

    def frame(self, name: str, camera: str, view: str, t: int) -> dict:
        """Camera ``view`` of source (name, camera) at step t, in the source's chaos frame."""
        frame = self._reader(name).frame(view, t)
        return self.chaos.camera(name, camera, frame) if self.chaos is not None else frame

    def metadata(self, name: str) -> dict:
        """Episode ``name``'s metadata (its source, units and rotation format, ...), as read when
        the dataset checked it: no file stays open in the process that forks the workers."""
        return self._metadata[name]

    def _reader(self, name: str) -> EpisodeReader:
        # Opened lazily, so each DataLoader worker holds its own file handles.
        if name in self._readers:
            self._readers.move_to_end(name)
            return self._readers[name]
        if len(self._readers) >= self._max_open:
            _, oldest = self._readers.popitem(last=False)
            oldest.close()
        self._readers[name] = self.store.open(name)
        return self._readers[name]

    def history_offsets(self, name: str, t: int, camera: str | None = None) -> list[int]:
        """The kept offsets (0 first) for step t: the sampler over the cached phi of the window
        of ``camera`` (default: the primary view)."""
        camera = camera or self.needs.views[0]
        key = f"{name}/{camera}"
        if key not in self._phi:
            self._phi[key] = self._reader(name).phi(camera)
        return history_offsets(self.needs, self._phi[key][t::-1])

    def __getitem__(self, index: int) -> Sample:
        needs = self.needs
        name, camera, t = self.locate_source(index)
        reader = self._reader(name)
        rng = np.random.default_rng([self.seed, self._epoch, index])
        cameras = (camera, *needs.views[1:])  # the episode's cameras, the primary's source first
        boxes = {
            view: crop_box(*reader.image_size(view), needs.crop_area, rng) if self.augment else None
            for view in cameras
        }
        current = [
            self.processor.view(self.frame(name, camera, v, t), needs.current_size, boxes[v])
            for v in cameras
        ]
        offsets = self.history_offsets(name, t, camera)
        # At history_size, or with history_from_current at current_size for the model to pool.
        history = [
            self.processor.history_view(self.frame(name, camera, camera, t - j), boxes[camera])
            for j in offsets[1:]
        ]
        steps = np.minimum(t + np.arange(needs.chunk), len(reader) - 1)
        actions = self.normalizer.normalize(self.actions(name, camera)[steps])
        return Sample(
            input_ids=self.processor.prompt_ids(reader.instruction, len(history)),
            current=current,
            history=history,
            history_offsets=offsets[1:],
            timestep=t,
            actions=torch.from_numpy(actions),
            state=torch.from_numpy(reader.proprio()[t]) if needs.proprio else None,
        )

    def collate(self, samples: list[Sample]):
        return self.processor.collate(samples)

    def __getstate__(self):
        # Open files do not cross process boundaries; each worker reopens its own.
        state = dict(self.__dict__)
        state["_readers"] = OrderedDict()
        return state
