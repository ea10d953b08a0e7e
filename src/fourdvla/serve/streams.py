"""Each session's episodes as the server keeps them: when a new one starts (a reset, or the
adapter's word), the step's reply in the adapter's protocol, the recording."""

from __future__ import annotations

import logging
import time
import weakref
from dataclasses import dataclass

import numpy as np

from fourdvla.geometry import valid_depth
from fourdvla.policy import NonFiniteAction, check_actions
from fourdvla.serve.adapters import Adapter

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Step:
    """What the adapter remembers of a session's last step."""

    instruction: str
    position: np.ndarray  # end-effector position (state[:3]), when the state has one
    actions: np.ndarray  # the reply, in the project's convention


class Stream:
    """One websocket connection's or HTTP session's episodes: when a new one starts, what was
    logged already, and the recording (``fourdvla.serve.record``). It holds no policy (the
    caller passes it), so an HTTP session's stream dies with its policy."""

    def __init__(self, adapter: Adapter, recording=None, name: str = "session"):
        self.adapter, self.recording, self.name = adapter, recording, name
        self.last: Step | None = None
        self.noted: set[str] = set()

    def reset(self, policy, why: str) -> None:
        policy.reset()
        self.last = None
        if self.recording is not None:
            self.recording.cut(why)

    async def answer(self, policy, observation: dict, batcher, anonymous: bool = False) -> dict:
        """The reply to one admitted observation: a reset, an observed frame or a step."""
        why = (
            "reset"
            if observation.get("reset")
            else self.adapter.new_episode(self.last, observation)
        )
        if why is not None:
            if why != "reset":
                log.info("%s: a new episode (%s)", self.name, why)
            self.reset(policy, why)
            if "cameras" not in observation:
                return {"reset": True}
        if observation.get("observe"):
            timing = await batcher.observe(policy, observation, anonymous=anonymous)
            if self.recording is not None:
                self.recording.add(observation, None, time.monotonic())
            return {"observed": True, "server_timing": timing}
        actions, timing = await batcher.step(policy, observation, anonymous=anonymous)
        reply = self.adapter.reply(actions, timing, self._notes(observation))
        try:  # the policy checked its actions; these are the ones that leave, in the protocol's
            check_actions(np.asarray(reply["actions"], dtype=np.float64))
        except NonFiniteAction:
            policy.discard()
            raise
        if self.recording is not None:
            self.recording.add(observation, actions, time.monotonic())
        state = np.asarray(observation.get("state", np.zeros(3)), dtype=np.float64)
        self.last = Step(observation["instruction"], state[:3], actions)
        return reply

    def _notes(self, observation: dict) -> dict:
        """``missing_depth``: the model's views with no valid depth pixel in this request (the
        spatial embedding is skipped there), logged once per session."""
        if not self.adapter.spatial:
            return {}
        cameras = observation["cameras"]
        missing = [
            v for v in self.adapter.views if not valid_depth(np.asarray(cameras[v]["depth"])).any()
        ]
        if missing and "depth" not in self.noted:
            self.noted.add("depth")
            log.warning(
                "%s: cameras %s send no depth: the spatial embedding is skipped for them, and a "
                "model trained with depth runs off its training inputs",
                self.name,
                missing,
            )
        return {"missing_depth": missing} if missing else {}

    def close(self) -> None:
        if self.recording is not None:
            self.recording.cut("closed")


class HttpStreams:
    """The stream of each HTTP session, kept as long as the session's policy lives (an evicted
    session's recording is written when its policy goes)."""

    def __init__(self, adapter: Adapter, recorder=None):
        self.adapter, self.recorder = adapter, recorder
        self._streams: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def of(self, policy) -> Stream:
        stream = self._streams.get(policy)
        if stream is None:
            recording = self.recorder and self.recorder.recording("http", self.adapter.views)
            stream = self._streams[policy] = Stream(self.adapter, recording, "HTTP session")
            weakref.finalize(policy, stream.close)
        return stream
