"""FourDVLAPolicy: closed-loop control with a 4D-VLA, one observation at a time.

The policy keeps the last ``window`` frames of the episode. Each step it runs the configured
sampler (memory bank sampling by default) over their phi features and feeds the current views
plus the kept history frames to the model.

With ``cache_history=True`` (the default) each frame's history inputs are computed once: its
primary view is resized to the history resolution and its phi features stored when it arrives,
and it is encoded by the frozen vision tower once, right after the step that brought it (a frame
is never history in its own step, so the encode is off that step's critical path; the server
sends the action first and batches these encodes over sessions). Later steps reuse them, so a
step encodes only the new frame. With ``history_from_current`` there is no such encode: the
frame's history features are derived from the step's own encode of its primary view (the model
returns them, ``predict`` stores them), so a cached step runs the vision tower on the current
views alone; only a frame taken with ``observe`` (no step of its own) is encoded afterwards.
``cache_history=False`` keeps the images and re-encodes every kept history frame at every step
(the naive way); both give the same actions.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fourdvla.model.modeling import FourDVLA
from fourdvla.model.processor import Sample, ViewInputs
from fourdvla.normalize import GRIPPER
from fourdvla.observation import validate_observation
from fourdvla.sampling import history_offsets, thumbnail_phi


class NonFiniteAction(RuntimeError):
    """The model predicted a NaN or an infinite action: it is never returned, and the frame of
    that step is not kept (the step is undone)."""


def check_actions(actions: np.ndarray) -> np.ndarray:
    """``actions`` if every value is finite, else NonFiniteAction: the last check before an
    action can reach a robot."""
    if not np.isfinite(actions).all():
        raise NonFiniteAction(
            "the model predicted a non-finite action (NaN or inf); nothing is executed and the "
            "frame is not kept"
        )
    return actions


@dataclass
class _Frame:
    phi: np.ndarray
    history: ViewInputs | None  # primary view as history (processor.history_view; None if k = 1)
    cached: bool = False  # its vision features are computed once (cache_history)

    @property
    def pending(self) -> bool:
        """Cached, but its vision features are not computed yet."""
        return self.cached and self.history.features is None


class FourDVLAPolicy:
    """Streams observations (the contract's dicts) into actions.

    ``step`` returns a (7,) float32 action [dx, dy, dz, droll, dpitch, dyaw, gripper] in the
    robot base frame and the units of the model's action statistics (gripper 0 open / 1 closed),
    or (chunk, 7) when the model predicts a chunk. Without statistics the translation and rotation
    stay in normalised units. ``act`` returns one (7,) action per observation, executing chunks
    open loop.
    """

    def __init__(
        self,
        model: FourDVLA,
        cache_history: bool = True,
        phi: Callable[[np.ndarray], np.ndarray] | None = None,
        execute: int = 1,
    ):
        """Args:
        model: the network (its processor carries the tokenizer and action statistics).
        cache_history: compute each frame's history inputs once, on arrival.
        phi: optional feature extractor for memory bank sampling, (H, W, 3) uint8 primary-view
            image -> 1-D features, instead of the thumbnail phi that training samples with (for
            sampling studies: the model then sees other history frames than in training).
        execute: actions of each predicted chunk ``act`` executes before it predicts again
            (1..chunk; 1 re-plans every step).
        """
        self.model = model.eval()
        self.config = model.config
        self.needs = model.config.data_needs()  # window and k as the sampler reads them
        self.processor = model.processor
        self.cache_history = cache_history
        self.phi = phi
        self.execute = check_execute(execute, self.config.chunk)
        self.last_offsets: list[int] = []
        self.reset()

    @classmethod
    def from_pretrained(
        cls,
        checkpoint: str | Path,
        *,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        token: str | bool | None = None,
        dtype: torch.dtype | None = None,
        device=None,
        **options,
    ) -> FourDVLAPolicy:
        """The policy of a checkpoint folder or Hub repository id (``FourDVLA.from_pretrained``:
        ``revision``, ``cache_dir``, ``token``, ``dtype``, ``device``); ``options`` are the
        policy's own (``cache_history``, ``phi``, ``execute``)."""
        model = FourDVLA.from_pretrained(
            checkpoint, dtype, device, revision=revision, cache_dir=cache_dir, token=token
        )
        return cls(model, **options)

    def reset(self) -> None:
        """Start a new episode: forget all frames and the actions still queued."""
        self._frames: deque[_Frame] = deque(maxlen=self.needs.window)
        self._timestep = 0
        self._queue: deque[np.ndarray] = deque()
        self.last_offsets = []
        self._before_step = (self._frames.copy(), 0, [])

    @torch.no_grad()
    def act(self, observation: dict | None) -> np.ndarray:
        """One observation -> the (7,) action to execute now, as ACT's action queue and openpi's
        action-chunk broker do: a prediction every ``execute`` steps queues the first ``execute``
        actions of its chunk; in between, the observation only enters the window (``observe``),
        so the history stays the one training saw. ``observation`` may be None where
        ``wants_observation()`` said it is not read."""
        if self._queue:
            if self.needs_every_frame:
                self.observe(observation)
            else:
                self._timestep += 1  # nothing reads the frame; the step count still advances
        else:
            actions = self.step(observation)
            self._queue.extend(actions[: self.execute] if actions.ndim == 2 else [actions])
        return self._queue.popleft()

    @property
    def needs_every_frame(self) -> bool:
        """Whether a frame taken between predictions is read later: by a history sampler
        (k > 1), or by the absolute temporal code, which counts the steps through ``observe``."""
        return self.needs.num_frames > 1 or self.config.temporal == "absolute"

    def wants_observation(self) -> bool:
        """Whether the next ``act`` reads its observation (it predicts, or the frame joins the
        history); when not, ``act(None)`` pops the queued action and the caller need not render
        one (a single-frame model executing a chunk)."""
        return not self._queue or self.needs_every_frame

    def _new_frame(self, camera: dict, history: ViewInputs | None) -> _Frame:
        if history is None and self.needs.num_frames > 1:
            history = self.processor.history_view(camera)
        phi = (self.phi or thumbnail_phi)(camera["rgb"])
        return _Frame(phi=phi, history=history, cached=history is not None and self.cache_history)

    def pending_frames(self) -> list[_Frame]:
        return [f for f in self._frames if f.pending]

    def _select(self) -> list[int]:
        # The window holds the newest frame first, as history_offsets reads it.
        return history_offsets(self.needs, np.stack([f.phi for f in self._frames]))

    @torch.no_grad()
    def step(self, observation: dict) -> np.ndarray:
        """One observation -> one action (or chunk): ``finish(predict([prepare(obs)])[0])``."""
        sample = self.prepare(observation)
        try:
            prediction = predict(self.model, [sample])[0]
            actions = self.finish(prediction)
        except Exception:
            self.discard()
            raise
        encode_pending(self.model, [self])
        return actions

    @torch.no_grad()
    def prepare(self, observation: dict) -> Sample:
        """Validate the observation, take its frame into the window (its history view is encoded
        once, after this step) and build the model input for this step. Raises ValueError,
        leaving the episode untouched, when the observation breaks the contract."""
        cfg = self.config
        obs = validate_observation(observation, cfg.views)
        cameras = obs["cameras"]
        own = None
        if self.needs.num_frames > 1:  # the primary view now and as history, in one go
            primary, own = self.processor.frame_views(cameras[cfg.views[0]])
        else:
            primary = self.processor.view(cameras[cfg.views[0]], cfg.current_size)
        others = [self.processor.view(cameras[v], cfg.current_size) for v in cfg.views[1:]]
        state = proprio_state(obs, cfg)
        before = (self._frames.copy(), self._timestep, self.last_offsets)
        self._push(obs, own)
        self._before_step = before
        try:
            offsets = self._select()
            self.last_offsets = offsets
            # Cached frames carry vision features; uncached ones carry pixels the model
            # re-encodes.
            history = [self._frames[j].history for j in offsets[1:]]
            derives = cfg.history_from_current and self._frames[0].pending
            return Sample(
                input_ids=self.processor.prompt_ids(obs["instruction"], len(history)),
                current=[primary, *others],
                history=history,
                history_offsets=offsets[1:],
                timestep=self._timestep,
                state=state,
                own_history=self._frames[0].history if derives else None,
            )
        except Exception:
            self.discard()
            raise

    @torch.no_grad()
    def observe(self, observation: dict) -> None:
        """Take a frame into the window without predicting: for the steps in which the robot
        executes the rest of a predicted chunk, so the history stays the one training saw.
        ``discard`` undoes it (its client left before the reply)."""
        obs = validate_observation(observation, self.config.views)
        before = (self._frames.copy(), self._timestep, self.last_offsets)
        self._push(obs)
        self._before_step = before
        self._timestep += 1

    def _push(self, obs: dict, history: ViewInputs | None = None) -> None:
        """Put a validated observation's frame into the window (index j = offset j), with its
        history view if already made; nothing changes if preparing it fails."""
        frame = self._new_frame(obs["cameras"][self.config.views[0]], history)
        encode_pending(self.model, [self])  # normally done already, right after the last step
        self._frames.appendleft(frame)

    def discard(self) -> None:
        """Undo the last ``prepare`` or ``observe`` (its step failed, or its client left before
        the reply): the episode is as it was before, so a failed step leaves no frame in the
        history."""
        self._frames, self._timestep, self.last_offsets = self._before_step

    def finish(self, prediction: np.ndarray) -> np.ndarray:
        """The model's (chunk, 7) normalised prediction -> the action(s) to execute;
        NonFiniteAction (the episode untouched by it: the caller undoes the step) for a NaN or
        inf, checked before the gripper's threshold turns a NaN into 0 and after the statistics
        scale the rest."""
        check_actions(prediction)
        actions = prediction.copy()
        actions[:, GRIPPER] = (prediction[:, GRIPPER] > 0).astype(np.float32)  # sigmoid > 0.5
        if self.processor.normalizer is not None:
            actions = check_actions(self.processor.normalizer.unnormalize(actions))
        self._timestep += 1
        return actions[0] if self.config.chunk == 1 else actions


def proprio_state(obs: dict, config) -> torch.Tensor | None:
    """The validated observation's state (D,) for a model that reads it (``config.proprio``, a
    FourDVLAConfig), None for one that does not; ValueError if it is missing or not D long."""
    if not config.proprio:
        return None
    if "state" not in obs:
        raise ValueError("state: the model reads the proprioceptive state (proprio); send it")
    if obs["state"].shape != (config.proprio_dim,):
        raise ValueError(
            f"state: the model reads {config.proprio_dim} values (proprio_dim), got "
            f"{obs['state'].shape[0]}"
        )
    return torch.from_numpy(obs["state"])


def check_execute(execute: int, chunk: int) -> int:
    """``execute`` if it is in 1..``chunk`` (a model's chunk length), else ValueError."""
    if not 1 <= execute <= chunk:
        raise ValueError(f"execute: {execute} must be in 1..{chunk} (the model's chunk)")
    return execute


@torch.no_grad()
def encode_pending(model: FourDVLA, policies: list[FourDVLAPolicy]) -> None:
    """Encode the newly arrived frames of ``policies`` (any number of episodes) in one vision
    tower pass and store their features in the frames' caches (with ``history_from_current``
    only frames whose step did not derive them: those taken with ``observe``)."""
    frames = [f for p in policies for f in p.pending_frames()]
    if not frames:
        return
    pixels = torch.stack([f.history.pixels for f in frames]).to(model.device, model.dtype)
    features = model.encode_history(pixels)
    for frame, feature in zip(frames, features, strict=True):
        frame.history = ViewInputs(frame.history.points, frame.history.point_mask, features=feature)


@torch.no_grad()
def predict(model: FourDVLA, samples: list[Sample]) -> list[np.ndarray]:
    """One forward pass over samples from any number of episodes (the server batches several
    robots' steps this way). Returns each sample's (chunk, 7) float32 prediction. A sample's
    ``own_history`` receives the history features the model derived from this pass."""
    inputs = model.processor.collate(samples).to(model.device, model.dtype)
    output = model(inputs)
    if output.history_features is not None:
        for sample, features in zip(samples, output.history_features, strict=True):
            if sample.own_history is not None:
                sample.own_history.features, sample.own_history.pixels = features, None
    return list(output.prediction.float().cpu().numpy())
