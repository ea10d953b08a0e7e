"""``fourdvla serve --record DIR``: every session's observations and replies, written as episodes
of the project's episode store (``fourdvla.data.store``), so a robot run can be replayed,
inspected with ``fourdvla data info DIR`` and fine-tuned on.

An episode is one websocket connection's or HTTP session's frames between resets (a reset, a new
episode the adapter detects, the connection closing, the session being evicted, the server
stopping), each camera of the model as the model saw it: RGB, depth (zeros where the request
sent none), and the K and ``cam_to_base`` used (the request's, or the calibration file's), in
the project's conventions whatever the protocol. ``actions`` (T, 7) holds the action the robot
executes after each frame in the project's convention: a step's first action, and for a frame
that only joined the history (``observe``) the next action of the last reply's chunk (the last
one again past its end); the extras ``replied`` (T,) and ``reply_actions`` (T, chunk, 7) keep
which frames were answered and the whole reply. Frames observed before a session's first reply,
and steps without a session (``POST /act`` with no ``session_id``), are not recorded.

Bounds: an episode is cut at ``max_steps`` frames (the frames a session holds in memory), and
at a change of instruction or image size (an episode has one of each). Once the store holds
``max_bytes``, nothing more is written (logged once), so the store grows past the limit by at
most one episode. Frames are validated and episodes written on a thread of their own, off the
event loop and the model's thread; each write is the store's own (atomic: a crash never leaves
a half-written episode listed).
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from fourdvla.data.episode import Episode
from fourdvla.data.store import EpisodeStore
from fourdvla.geometry import valid_depth
from fourdvla.observation import validate_observation

MAX_EPISODE_STEPS = 1000
log = logging.getLogger(__name__)


@dataclass
class _Frame:
    observation: dict  # validated: numpy arrays of the model's views
    action: np.ndarray  # (7,) executed after this frame
    reply: np.ndarray | None  # (chunk, 7) when the frame was answered
    time: float  # time.monotonic() at arrival


class Recorder:
    """Writes the episodes of every session's ``Recording`` into the store at ``root``."""

    def __init__(
        self,
        root,
        max_bytes: int,
        max_steps: int = MAX_EPISODE_STEPS,
        about: dict | None = None,
    ):
        if max_bytes <= 0 or max_steps < 1:
            raise ValueError("record: the size limit must be > 0 bytes and max_steps >= 1")
        self.store = EpisodeStore(root, create=True)
        self.max_bytes, self.max_steps = max_bytes, max_steps
        self.about = dict(about or {})
        self.bytes = sum(entry["bytes"] for entry in self.store.index.values())
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fourdvla-record")
        self._open: set[Recording] = set()
        self._lock = threading.Lock()  # _open and closed: the loop and finalizers touch them
        self._full_logged = False
        self.closed = False

    def recording(self, kind: str, views: Sequence[str]) -> Recording:
        """A new session's recording; ``kind`` (websocket, http) names its episodes."""
        recording = Recording(self, kind, tuple(views))
        with self._lock:
            self._open.add(recording)
        return recording

    def submit(self, work, *args) -> None:
        with self._lock:
            if not self.closed:
                self._writer.submit(_logged, work, *args)

    def forget(self, recording: Recording) -> None:
        with self._lock:
            self._open.discard(recording)

    def close(self) -> None:
        """Write what every open recording holds, then stop (waits for the writes)."""
        with self._lock:
            if self.closed:
                return
            recordings = list(self._open)
        for recording in recordings:
            recording.cut("server stopped")
        with self._lock:
            self.closed = True
        self._writer.shutdown(wait=True)

    def write(self, name: str, episode: Episode) -> None:
        """Write one episode unless the store is full (on the writer thread)."""
        if self.bytes >= self.max_bytes:
            if not self._full_logged:
                self._full_logged = True
                log.warning(
                    "record: %s holds %.1f MB, the limit: no more episodes are recorded",
                    self.store.root,
                    self.bytes / 1e6,
                )
            return
        self.store.write(name, episode)
        self.bytes += self.store.index[name]["bytes"]


def _logged(work, *args) -> None:
    try:
        work(*args)
    except Exception:  # a failed write (disk full) must not stop the server
        log.exception("record: a frame or an episode could not be written")


class Recording:
    """One session's frames; ``add`` and ``cut`` return at once (the work is the writer's)."""

    def __init__(self, recorder: Recorder, kind: str, views: tuple[str, ...]):
        self.recorder, self.kind, self.views = recorder, kind, views
        self._frames: list[_Frame] = []  # these three are touched on the writer thread only
        self._chunk: np.ndarray | None = None
        self._since = 0

    def add(self, observation: dict, actions: np.ndarray | None, arrival: float) -> None:
        """A frame and the reply's actions (None: the frame only joined the history)."""
        self.recorder.submit(self._append, observation, actions, arrival)

    def cut(self, why: str) -> None:
        """End the episode (``why`` goes into its metadata)."""
        self.recorder.submit(self._flush, why)
        if why in ("closed", "server stopped"):
            self.recorder.forget(self)

    def _append(self, observation: dict, actions: np.ndarray | None, arrival: float) -> None:
        if actions is not None:
            self._chunk, self._since = np.atleast_2d(np.asarray(actions, dtype=np.float32)), 0
        elif self._chunk is None:
            return  # no reply yet in this session: the action after the frame is unknown
        else:
            self._since += 1
        obs = validate_observation(observation, self.views)
        if self._frames and not _same_layout(self._frames[0].observation, obs):
            self._flush("instruction or image size changed")
        action = self._chunk[min(self._since, len(self._chunk) - 1)]
        reply = self._chunk if actions is not None else None
        self._frames.append(_Frame(obs, action, reply, arrival))
        if len(self._frames) >= self.recorder.max_steps:
            self._flush("step limit")

    def _flush(self, why: str) -> None:
        frames, self._frames = self._frames, []
        if why not in ("step limit", "instruction or image size changed"):
            self._chunk = None  # a new episode: no reply of it yet
        if frames:
            name = f"{self.kind}-{time.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(4)}"
            self.recorder.write(name, _episode(frames, self.kind, why, self.recorder.about))


def _same_layout(first: dict, obs: dict) -> bool:
    sizes = [c["rgb"].shape for c in first["cameras"].values()]
    state = first.get("state")
    return (
        obs["instruction"] == first["instruction"]
        and [c["rgb"].shape for c in obs["cameras"].values()] == sizes
        and (state is None) == (obs.get("state") is None)
        and (state is None or state.shape == obs["state"].shape)
    )


def _episode(frames: list[_Frame], kind: str, why: str, about: dict) -> Episode:
    first = frames[0].observation
    cameras = {
        name: {
            key: np.stack([f.observation["cameras"][name][key] for f in frames])
            for key in ("rgb", "depth", "K", "cam_to_base")
        }
        for name in first["cameras"]
    }
    chunk = max((len(f.reply) for f in frames if f.reply is not None), default=1)
    replies = np.zeros((len(frames), chunk, 7), dtype=np.float32)
    for i, f in enumerate(frames):
        if f.reply is not None:
            replies[i, : len(f.reply)] = f.reply
    has_state = first.get("state") is not None
    return Episode(
        instruction=first["instruction"],
        actions=np.stack([f.action for f in frames]),
        cameras=cameras,
        timestamps=np.array([f.time - frames[0].time for f in frames]),
        proprio=np.stack([f.observation["state"] for f in frames]) if has_state else None,
        metadata={
            "source": "fourdvla serve --record",
            "connection": kind,
            "ended_by": why,
            "recorded_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "missing_depth": sorted(
                name for name, c in cameras.items() if not valid_depth(c["depth"]).any()
            ),
            **about,
        },
        extras={
            "replied": np.array([f.reply is not None for f in frames]),
            "reply_actions": replies,
        },
    )
