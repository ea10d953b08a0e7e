"""Record LIBERO episodes (scripted expert or replayed actions) as calibrated RGB-D HDF5 files.

An episode is first rolled out without rendering, keeping the simulator state before each
action; the requested cameras are then rendered by replaying those states. Physics is about 16 ms
a step and each camera render about 100 ms, so this never renders a frame that is not kept.

Layout of one episode file (``docs/sim-episodes.md`` has the full description)::

    /actions                    (T, 7) float32   project actions (base frame, gripper 0 / 1)
    /states                     (T, S) float64   simulator state before each action
    /proprio                    (T, 8) float32   eef position, Euler xyz (base frame), fingers
    /cameras/<name>/rgb         (T, H, W, 3) uint8, gzip
    /cameras/<name>/depth       (T, H, W) float32 metres, 0 = missing, gzip (lossless)
    /cameras/<name>/K           (T, 3, 3) float64
    /cameras/<name>/cam_to_base (T, 4, 4) float64
    /model_xml                  the compiled scene, to re-render the states exactly
    attributes: format, instruction, suite, task, init_state, seed, success, steps, source,
                cameras, control_hz

Files are written to ``<name>.h5.partial`` and renamed when complete, so a reader never takes an
interrupted episode for a whole one, and a re-run skips the episodes already there.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "fourdvla.sim.episode/1"
CONTROL_HZ = 20


@dataclass(frozen=True)
class RecordJob:
    """One episode to record.

    Attributes:
        suite / task / init_state / seed: which LIBERO episode.
        cameras: camera names to render; rig: MV-Bench azimuths to add as cameras ``mv_<az>``.
        height / width: image size in pixels.
        out: output folder; actions: (T, 7) project actions to replay instead of the expert.
    """

    suite: str
    task: int
    init_state: int
    out: str
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    rig: tuple[int, ...] = ()
    height: int = 128
    width: int = 128
    seed: int = 0
    actions: np.ndarray | None = field(default=None, compare=False)

    @property
    def path(self) -> Path:
        return Path(self.out) / f"{self.suite}_task{self.task:02d}_init{self.init_state:02d}.h5"


def rollout(env, job: RecordJob) -> tuple[np.ndarray, np.ndarray, bool]:
    """Run the expert (or replay ``job.actions``) without rendering.

    Returns the states before each action (T, S), the project actions (T, 7) and success.
    """
    env.reset(job.init_state, seed=job.seed, render=False)
    expert = None
    if job.actions is None:
        from fourdvla.sim.expert import expert_for_task

        expert = expert_for_task(env)
    states, actions = [], []
    success = False
    for t in range(env.max_steps):
        if job.actions is not None:
            if t >= len(job.actions):
                break
            action = np.asarray(job.actions[t], dtype=np.float64)
        else:
            action = env.from_libero_action(expert.act(env.raw))
        states.append(env.get_state())
        actions.append(action)
        _, success, done = env.step(action, render=False)
        if done:
            break
    return np.stack(states), np.stack(actions).astype(np.float32), success


def render_states(env, states: np.ndarray) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray]:
    """Render every requested camera at each state. Returns per camera stacked rgb, depth, K,
    cam_to_base, and the (T, 8) proprio."""
    frames: dict[str, dict[str, list]] = {name: {} for name in env.cameras}
    proprio = []
    for state in states:
        env.set_state(state)
        for name in env.cameras:
            for key, value in env.camera(name).items():
                frames[name].setdefault(key, []).append(value)
        proprio.append(env.proprio())
    stacked = {name: {k: np.stack(v) for k, v in parts.items()} for name, parts in frames.items()}
    return stacked, np.stack(proprio)


def write_episode(path: Path, attrs: dict, arrays: dict, cameras: dict) -> None:
    """Write one episode atomically (``.partial`` then rename)."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with h5py.File(partial, "w") as f:
        for key, value in attrs.items():
            f.attrs[key] = value
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        for name, parts in cameras.items():
            group = f.create_group(f"cameras/{name}")
            for key, value in parts.items():
                image = key in ("rgb", "depth")
                group.create_dataset(
                    key,
                    data=value,
                    chunks=(1, *value.shape[1:]) if image else None,
                    compression="gzip" if image else None,
                    compression_opts=4 if image else None,
                )
    os.replace(partial, path)


def record(job: RecordJob, env=None) -> dict:
    """Record one episode (skipped if its file exists). Returns a summary dict."""
    from fourdvla.sim.env import LiberoEnv
    from fourdvla.sim.rig import LIBERO_TABLETOP_RIG

    if job.path.exists():
        return {"path": str(job.path), "skipped": True}
    rig = LIBERO_TABLETOP_RIG.cameras(job.rig) if job.rig else []
    cameras = tuple(job.cameras) + tuple(spec.name for spec in rig)
    if env is None:
        env = LiberoEnv(
            job.suite,
            job.task,
            cameras=cameras,
            extra_cameras=rig,
            height=job.height,
            width=job.width,
            hard_reset=False,
        )
    states, actions, success = rollout(env, job)
    frames, proprio = render_states(env, states)
    attrs = {
        "format": FORMAT,
        "instruction": env.instruction,
        "suite": job.suite,
        "task": job.task,
        "init_state": job.init_state,
        "seed": job.seed,
        "success": bool(success),
        "steps": len(actions),
        "source": "replay" if job.actions is not None else "fourdvla.sim.expert",
        "cameras": list(cameras),
        "control_hz": CONTROL_HZ,
    }
    arrays = {
        "actions": actions,
        "states": states,
        "proprio": proprio,
        "model_xml": np.bytes_(env.model_xml()),
    }
    write_episode(job.path, attrs, arrays, frames)
    return {
        "path": str(job.path),
        "skipped": False,
        "success": bool(success),
        "steps": len(actions),
    }


def _worker(jobs: Sequence[RecordJob], queue) -> None:
    """Record jobs in this process, reusing one env per task (created here: EGL contexts do not
    survive a fork)."""
    from fourdvla.sim.env import LiberoEnv
    from fourdvla.sim.rig import LIBERO_TABLETOP_RIG

    env, key = None, None
    for job in jobs:
        try:
            if job.path.exists():
                queue.put({"path": str(job.path), "skipped": True})
                continue
            if key != (job.suite, job.task):
                if env is not None:
                    env.close()
                rig = LIBERO_TABLETOP_RIG.cameras(job.rig) if job.rig else []
                env = LiberoEnv(
                    job.suite,
                    job.task,
                    cameras=tuple(job.cameras) + tuple(s.name for s in rig),
                    extra_cameras=rig,
                    height=job.height,
                    width=job.width,
                    hard_reset=False,
                )
                key = (job.suite, job.task)
            queue.put(record(job, env))
        except Exception as exc:  # noqa: BLE001 - one bad episode must not stop the others
            queue.put({"path": str(job.path), "error": f"{type(exc).__name__}: {exc}"})


def record_all(jobs: Sequence[RecordJob], workers: int = 1, progress: bool = True) -> list[dict]:
    """Record many episodes over ``workers`` processes with a progress bar."""
    import multiprocessing as mp
    import queue as queues

    from tqdm import tqdm

    jobs = list(jobs)
    context = mp.get_context("spawn")
    queue = context.Queue()
    shards = [jobs[i::workers] for i in range(workers)]
    procs = [context.Process(target=_worker, args=(shard, queue)) for shard in shards if shard]
    for p in procs:
        p.start()
    results = []
    with tqdm(total=len(jobs), desc="episodes", disable=not progress) as bar:
        while len(results) < len(jobs):
            try:
                result = queue.get(timeout=5)
            except queues.Empty:
                if any(p.is_alive() for p in procs):
                    continue
                # A worker died without reporting (a crash in the simulator): say which.
                reported = {r["path"] for r in results}
                results += [
                    {"path": str(j.path), "error": "worker process died"}
                    for j in jobs
                    if str(j.path) not in reported
                ]
                break
            results.append(result)
            done = [r for r in results if "success" in r]
            bar.set_postfix(success=f"{sum(r['success'] for r in done)}/{len(done)}")
            bar.update()
    for p in procs:
        p.join()
    return results
