"""One closed-loop episode: the policy drives a LIBERO simulator until success or the step
limit, under the common protocol (reset, 10 wait steps, then the policy)."""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from fourdvla.durable import replace_file
from fourdvla.jobs import error_reason
from fourdvla.sim.env import CONTROL_HZ


@dataclass(frozen=True)
class EvalJob:
    """One episode. ``camera_map`` maps the model's view names to simulator camera names (the
    identity for LIBERO; the primary view to ``mv_<azimuth>`` for MV-Bench)."""

    suite: str
    task: int
    init_state: int
    seed: int
    camera_map: tuple[tuple[str, str], ...]
    rig: tuple[int, ...] = ()
    group: str = ""

    @property
    def key(self) -> str:
        views = ",".join(f"{v}={c}" for v, c in self.camera_map)
        return f"{self.suite}/{self.task}/{self.init_state}/{self.seed}/{views}"

    def record(self, success: bool, steps: int, **fields) -> dict:
        """The episode's record (a line of ``episodes.jsonl``; LeRobot's reward fields)."""
        return {
            "key": self.key,
            "group": self.group,
            "suite": self.suite,
            "task": self.task,
            "init_state": self.init_state,
            "seed": self.seed,
            "camera_map": dict(self.camera_map),
            "success": bool(success),
            "steps": steps,
            "sum_reward": float(success),
            "max_reward": float(success),
            **fields,
        }


def run_episode(env, policy, job: EvalJob, max_steps: int = 0, video_path: Path | None = None):
    """One closed-loop episode (``max_steps``: 0 = the suite's limit); the policy executes its
    chunks as it was set to (``FourDVLAPolicy.act``), and a step whose frame the policy will not
    read (``wants_observation``) is not rendered. Returns the record; with ``video_path``,
    writes the primary view's frames there (every step rendered)."""
    camera_map = dict(job.camera_map)
    obs = env.reset(job.init_state, seed=job.seed)
    policy.reset()
    frames, success, steps = [], False, 0
    limit = max_steps or env.max_steps
    tick = time.perf_counter()
    while steps < limit:
        steps += 1
        seen = None
        if obs is not None:
            seen = {
                "instruction": obs["instruction"],
                "cameras": {view: obs["cameras"][cam] for view, cam in camera_map.items()},
                "state": obs["state"],  # proprioception: read by a model with the proprio token
            }
        action = policy.act(seen)
        # Render only a frame someone reads: the policy's next step, or the video.
        render = video_path is not None or policy.wants_observation()
        obs, success, done = env.step(action, render=render)
        if video_path is not None:
            frames.append(obs["cameras"][next(iter(camera_map.values()))]["rgb"])
        if success or done:
            break
    record = job.record(success, steps, episode_s=time.perf_counter() - tick)
    if video_path is not None and frames:
        write_video(video_path, frames)
        record["video_path"] = str(video_path)
    return record


def write_video(path: Path, frames) -> None:
    """An mp4 written beside ``path`` and renamed onto it (``fourdvla.durable``): a worker that
    dies, on any node, leaves no half video under the name."""
    import imageio.v2 as imageio  # the sim extra

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")  # the suffix: mp4
    try:
        imageio.mimwrite(tmp, frames, fps=CONTROL_HZ, macro_block_size=1)
        replace_file(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def crashed_record(job: EvalJob, exc: Exception) -> dict:
    """The record of an episode that raised: not a success, with the error and where it came
    from. A crash says nothing of the model's skill: reports count crashes apart, and a resumed
    evaluation runs crashed episodes again."""
    return job.record(
        False,
        0,
        error=error_reason(exc),
        traceback=traceback.format_exc(limit=5),
    )
