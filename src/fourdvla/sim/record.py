"""Record LIBERO episodes (scripted expert or replayed actions) into an episode store.

An episode is first rolled out without rendering, keeping the simulator state before each
action; the requested cameras are then rendered by replaying those states. Physics is about 19 ms
a step and, with software OpenGL, each camera render 120-150 ms (``benchmarks/sim_throughput.py``),
so this never renders a frame that is not kept.

Episodes go into a ``fourdvla.data.EpisodeStore`` (``docs/data-format.md``), named
``<suite>_task<kk>_init<ss>``, with the simulator states and the compiled scene (``model_xml``) as
extras so any frame can be rendered again exactly. Writes are atomic and a re-run skips the
episodes already in the store.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

CONTROL_HZ = 20


@dataclass(frozen=True)
class RecordJob:
    """One episode to record.

    Attributes:
        suite / task / init_state / seed: which LIBERO episode.
        out: the episode store's folder (created if needed).
        cameras: camera names to render; rig: MV-Bench azimuths to add as cameras ``mv_<az>``.
        height / width: image size in pixels.
        actions: (T, 7) project actions to replay instead of running the expert.
        keep_failed: also store expert rollouts that fail the task (dropped by default).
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
    keep_failed: bool = False

    @property
    def name(self) -> str:
        return f"{self.suite}_task{self.task:02d}_init{self.init_state:02d}"


def rollout(env, job: RecordJob) -> tuple[np.ndarray, np.ndarray, bool]:
    """Run the expert (or replay ``job.actions``) without rendering.

    Returns the states before each action (T, S), the project actions (T, 7) and success.
    """
    env.reset(job.init_state, seed=job.seed, render=False)
    expert = None
    if job.actions is None:
        from fourdvla.sim.expert import expert_for_task

        expert = expert_for_task(env.suite, env.task_index, env.raw)
        expert.reset(env.raw)  # after the wait steps: the objects have settled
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


def make_env(job: RecordJob):
    """The simulator a job needs: its cameras plus the rig views it asks for."""
    from fourdvla.sim.env import LiberoEnv
    from fourdvla.sim.rig import LIBERO_TABLETOP_RIG

    rig = LIBERO_TABLETOP_RIG.cameras(job.rig) if job.rig else []
    return LiberoEnv(
        job.suite,
        job.task,
        cameras=tuple(job.cameras) + tuple(spec.name for spec in rig),
        extra_cameras=rig,
        height=job.height,
        width=job.width,
        hard_reset=False,
    )


def record(job: RecordJob, env=None, store=None) -> dict:
    """Record one episode (skipped if the store has it). ``env`` must be ``make_env(job)``'s
    kind; one is made when not given. Returns a summary dict."""
    from fourdvla.data.store import Episode, EpisodeStore

    if store is None:  # not ``store or``: an empty store is falsy (it has a length)
        store = EpisodeStore(job.out, create=True)
    if job.name in store:
        return {"name": job.name, "skipped": True}
    env = env or make_env(job)
    states, actions, success = rollout(env, job)
    if not success and job.actions is None and not job.keep_failed:
        return {
            "name": job.name,
            "skipped": False,
            "success": False,
            "dropped": True,
            "steps": len(actions),
        }
    frames, proprio = render_states(env, states)
    metadata = {
        "source": "replay" if job.actions is not None else "fourdvla.sim.expert",
        "simulator": "LIBERO (robosuite 1.4, MuJoCo)",
        "robot": "franka_panda",
        "suite": job.suite,
        "task": job.task,
        "init_state": job.init_state,
        "seed": job.seed,
        "success": bool(success),
        "control_hz": CONTROL_HZ,
        "action_units": "LIBERO OSC_POSE controller units",
        "image_orientation": "vertical flip of MuJoCo's render (geometrically correct)",
    }
    episode = Episode(
        instruction=env.instruction,
        actions=actions,
        cameras=frames,
        timestamps=np.arange(len(actions)) / CONTROL_HZ,
        proprio=proprio,
        metadata=metadata,
        extras={"states": states, "model_xml": np.bytes_(env.model_xml())},
    )
    store.write(job.name, episode)
    return {"name": job.name, "skipped": False, "success": bool(success), "steps": len(actions)}


def _worker(jobs: Sequence[RecordJob], queue) -> None:
    """Record jobs in this process, reusing one env per task and cameras (made here: EGL
    contexts do not survive a fork) and one store per ``out`` folder."""
    from fourdvla.data.store import EpisodeStore

    env, key, stores = None, None, {}
    for job in jobs:
        try:
            if job.out not in stores:
                stores[job.out] = EpisodeStore(job.out, create=True)
            store = stores[job.out]
            if job.name in store:
                queue.put({"name": job.name, "skipped": True})
                continue
            wanted = (job.suite, job.task, job.cameras, job.rig, job.height, job.width)
            if key != wanted:
                if env is not None:
                    env.close()
                env, key = make_env(job), wanted
            queue.put(record(job, env, store))
        except Exception as exc:  # noqa: BLE001 - one bad episode must not stop the others
            queue.put({"name": job.name, "error": f"{type(exc).__name__}: {exc}"})


def record_all(jobs: Sequence[RecordJob], workers: int = 1, progress: bool = True) -> list[dict]:
    """Record many episodes over ``workers`` processes with a progress bar."""
    import multiprocessing as mp
    import queue as queues

    from tqdm import tqdm

    from fourdvla.data.store import EpisodeStore

    jobs = list(jobs)
    for root in {job.out for job in jobs}:  # create each store once, before the workers race
        EpisodeStore(root, create=True)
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
                reported = {r["name"] for r in results}
                results += [
                    {"name": j.name, "error": "worker process died"}
                    for j in jobs
                    if j.name not in reported
                ]
                break
            results.append(result)
            done = [r for r in results if "success" in r]
            bar.set_postfix(success=f"{sum(r['success'] for r in done)}/{len(done)}")
            bar.update()
    for p in procs:
        p.join()
    return results
