"""LIBERO demonstrations with depth: re-render the original HDF5 demo files in the simulator.

LIBERO's demo files (robomimic layout) hold, per demo ``data/demo_<i>``: ``actions`` (T, 7) in
the controller's convention (gripper -1 open / +1 close), ``states`` (T, S) simulator states,
128 x 128 RGB under ``obs/``, and the compiled scene as the attribute ``model_file``; the file's
``data`` group names the task's BDDL file in its attributes. There is no depth and no camera
calibration, so each demo's states are set in the simulator, in the demo's own scene, and the
requested cameras are rendered with metric depth, K and cam_to_base.

Dropped, as OpenVLA's regenerated LIBERO data does: no-op actions (norm of the six deltas below
1e-4 with the gripper command unchanged) with their frames, and demos whose replay fails the task
(the task's success check on the demo's last state). ``convert`` reports how many of each.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NOOP_THRESHOLD = 1e-4
CONTROL_HZ = 20


@dataclass(frozen=True)
class DemoFile:
    """Where a LIBERO demo file's task lives."""

    path: str
    suite: str
    task: int
    demos: tuple[str, ...]


def find_task(bddl_file: str) -> tuple[str, int]:
    """(suite, task index) of a BDDL file name, searched in every suite."""
    from fourdvla.sim.env import MAX_STEPS, _libero

    _, benchmark, *_ = _libero()
    name = Path(bddl_file).name
    for suite in MAX_STEPS:
        bench = benchmark.get_benchmark_dict()[suite]()
        for i in range(bench.get_num_tasks()):
            if bench.get_task(i).bddl_file == name:
                return suite, i
    raise ValueError(f"bddl_file: {name!r} is not a task of any LIBERO suite")


def _bddl_name(attrs) -> str:
    """The task's BDDL file from the ``data`` group's attributes (the layouts seen in the wild)."""
    if "bddl_file_name" in attrs:
        return str(attrs["bddl_file_name"])
    if "env_args" in attrs:
        env_args = json.loads(attrs["env_args"])
        kwargs = env_args.get("env_kwargs", {})
        for candidate in (kwargs.get("bddl_file_name"), env_args.get("bddl_file")):
            if candidate:
                return str(candidate)
    raise ValueError("no bddl_file_name or env_args attribute on the 'data' group")


def open_demo_file(path: str | Path) -> DemoFile:
    """Check a LIBERO demo file and find its task. ValueError names the file on any problem."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if "data" not in f:
                raise ValueError("no 'data' group: not a LIBERO demo file")
            suite, task = find_task(_bddl_name(f["data"].attrs))
            demos = sorted(
                (k for k in f["data"] if k.startswith("demo_")), key=lambda k: int(k.split("_")[1])
            )
            if not demos:
                raise ValueError("no demos")
    except OSError as exc:
        raise ValueError(f"{path}: not a readable HDF5 file ({exc})") from None
    except (ValueError, KeyError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    return DemoFile(str(path), suite, task, tuple(demos))


def noop_mask(actions: np.ndarray) -> np.ndarray:
    """True for the no-op steps: deltas' norm below 1e-4 and the gripper command unchanged."""
    actions = np.asarray(actions)
    still = np.linalg.norm(actions[:, :6], axis=1) < NOOP_THRESHOLD
    previous = np.concatenate([[actions[0, 6]], actions[:-1, 6]])
    return still & (actions[:, 6] == previous)


def episode_name(demo_file: DemoFile, demo: str) -> str:
    return f"{Path(demo_file.path).stem}_{demo}"


def convert_demo(env, demo_file: DemoFile, demo: str, keep_failed: bool = False):
    """Re-render one demo. Returns (Episode or None, reason it was dropped or None, no-ops)."""
    import h5py

    from fourdvla.data.store import Episode
    from fourdvla.sim.record import render_states

    where = f"{demo_file.path}: data/{demo}"
    with h5py.File(demo_file.path, "r") as f:
        g = f[f"data/{demo}"]
        try:
            actions, states = g["actions"][:], g["states"][:]
        except KeyError as exc:
            raise ValueError(f"{where}: missing {exc}") from None
        xml = g.attrs.get("model_file")
    if actions.ndim != 2 or actions.shape[1] != 7 or len(actions) != len(states):
        raise ValueError(f"{where}: actions {actions.shape} and states {states.shape} differ")
    if xml is not None:
        env.load_model_xml(xml if isinstance(xml, str) else xml.decode())
    env.set_state(states[-1])
    if not env.success() and not keep_failed:
        return None, "replay fails the task", 0
    keep = ~noop_mask(actions)
    if not keep.any():
        return None, "only no-op actions", len(actions)
    frames, proprio = render_states(env, states[keep])
    project = np.stack([env.from_libero_action(a) for a in actions[keep]]).astype(np.float32)
    metadata = {
        "source": "libero demo",
        "file": str(demo_file.path),
        "demo": demo,
        "suite": demo_file.suite,
        "task": demo_file.task,
        "robot": "franka_panda",
        "success": bool(env.success()),
        "control_hz": CONTROL_HZ,
        "noops_removed": int((~keep).sum()),
        "action_units": "LIBERO OSC_POSE controller units",
        "image_orientation": "vertical flip of MuJoCo's render (geometrically correct)",
    }
    episode = Episode(
        instruction=env.instruction,
        actions=project,
        cameras=frames,
        timestamps=np.flatnonzero(keep) / CONTROL_HZ,  # original times, gaps where no-ops were
        proprio=proprio,
        metadata=metadata,
        extras={"states": states[keep], "model_xml": np.bytes_(env.model_xml())},
    )
    return episode, None, int((~keep).sum())


@dataclass(frozen=True)
class RenderJob:
    """Demos of one file to render into ``store`` with these cameras and size."""

    demo_file: DemoFile
    demos: tuple[str, ...]
    store: str
    cameras: tuple[str, ...]
    rig: tuple[int, ...]
    height: int
    width: int
    keep_failed: bool = False


def _render_worker(jobs: Sequence[RenderJob], queue) -> None:
    from fourdvla.data.store import EpisodeStore
    from fourdvla.sim.env import LiberoEnv
    from fourdvla.sim.rig import LIBERO_TABLETOP_RIG

    env, key = None, None
    for job in jobs:
        store = EpisodeStore(job.store)
        rig = LIBERO_TABLETOP_RIG.cameras(job.rig) if job.rig else []
        for demo in job.demos:
            name = episode_name(job.demo_file, demo)
            try:
                if name in store:
                    queue.put({"name": name, "status": "present"})
                    continue
                wanted = (job.demo_file.suite, job.demo_file.task)
                if key != wanted:
                    if env is not None:
                        env.close()
                    env = LiberoEnv(
                        *wanted,
                        cameras=tuple(job.cameras) + tuple(s.name for s in rig),
                        extra_cameras=rig,
                        height=job.height,
                        width=job.width,
                        hard_reset=False,
                    )
                    key = wanted
                episode, reason, noops = convert_demo(env, job.demo_file, demo, job.keep_failed)
                if episode is None:
                    queue.put({"name": name, "status": "dropped", "reason": reason})
                    continue
                store.write(name, episode)
                queue.put(
                    {
                        "name": name,
                        "status": "written",
                        "steps": len(episode),
                        "noops_removed": noops,
                    }
                )
            except Exception as exc:  # noqa: BLE001 - a bad demo is reported, the rest goes on
                queue.put(
                    {"name": name, "status": "dropped", "reason": f"{type(exc).__name__}: {exc}"}
                )


def convert(
    paths: Sequence[str | Path],
    store_root: str | Path,
    cameras: Sequence[str] = ("agentview", "robot0_eye_in_hand"),
    rig: Sequence[int] = (),
    height: int = 128,
    width: int = 128,
    workers: int = 1,
    keep_failed: bool = False,
    progress: bool = True,
) -> dict:
    """Convert LIBERO demo files into the episode store. Returns the report: per-demo results,
    counts of written / already present / dropped demos, the drop reasons, no-ops removed."""
    import multiprocessing as mp
    import queue as queues

    from tqdm import tqdm

    from fourdvla.data.store import EpisodeStore

    EpisodeStore(store_root, create=True)
    results, jobs = [], []
    for path in paths:
        try:
            demo_file = open_demo_file(path)
        except ValueError as exc:
            results.append({"name": str(path), "status": "dropped", "reason": str(exc)})
            continue
        for i in range(workers):  # split each file's demos over the workers
            demos = demo_file.demos[i::workers]
            if demos:
                jobs.append(
                    RenderJob(
                        demo_file,
                        demos,
                        str(store_root),
                        tuple(cameras),
                        tuple(rig),
                        height,
                        width,
                        keep_failed,
                    )
                )
    total = len(results) + sum(len(j.demos) for j in jobs)
    context = mp.get_context("spawn")  # each worker makes its own renderer
    queue = context.Queue()
    procs = [
        context.Process(target=_render_worker, args=(jobs[i::workers], queue))
        for i in range(workers)
        if jobs[i::workers]
    ]
    for p in procs:
        p.start()
    with tqdm(total=total, initial=len(results), desc="demos", disable=not progress) as bar:
        while len(results) < total:
            try:
                results.append(queue.get(timeout=5))
                bar.update()
            except queues.Empty:
                if not any(p.is_alive() for p in procs):
                    results.append(
                        {"name": "?", "status": "dropped", "reason": "a worker process died"}
                    )
                    break
    for p in procs:
        p.join()
    status = Counter(r["status"] for r in results)
    return {
        "written": status["written"],
        "present": status["present"],
        "dropped": status["dropped"],
        "drop_reasons": dict(Counter(r["reason"] for r in results if r["status"] == "dropped")),
        "noops_removed": sum(r.get("noops_removed", 0) for r in results),
        "demos": results,
    }
