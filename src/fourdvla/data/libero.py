"""LIBERO episodes into the episode store: recorded from the scripted expert (or replayed
actions), or re-rendered from LIBERO's demo files, through one episode builder.

Recorded episodes are named ``<suite>_task<kk>_init<ss>``; re-rendered demos
``<file stem>_demo_<i>``. Every episode keeps the simulator states and the compiled scene
(``model_xml``) as extras, so any frame can be rendered again exactly. Writes are atomic and a
re-run skips the episodes already in the store; both run over worker processes or Ray actors
(``fourdvla.jobs``), each keeping one simulator while the task and cameras stay the same.

LIBERO's demo files (robomimic layout) hold, per demo ``data/demo_<i>``: ``actions`` (T, 7) in
the controller's convention (gripper -1 open / +1 close), ``states`` (T, S) simulator states,
128 x 128 RGB under ``obs/``, and the compiled scene as the attribute ``model_file``; the file's
``data`` group names the task's BDDL file in its attributes. There is no depth and no camera
calibration, so each demo's states are set in the simulator, in the demo's own scene, and the
requested cameras are rendered with metric depth, K and cam_to_base.

Dropped from demos, as OpenVLA's regenerated LIBERO data does: no-op actions (norm of the six
deltas below 1e-4 with the gripper command unchanged) with their frames, and demos whose replay
fails the task (the task's success check on the demo's last state). ``convert`` reports how many
of each.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fourdvla.data.episode import Episode, EpisodeReader
from fourdvla.data.store import EpisodeStore
from fourdvla.jobs import LOCAL, Backend, Resources, row, run
from fourdvla.sim.cameras import DEFAULT_CAMERAS, LIBERO_TABLETOP_RIG, RandomViews
from fourdvla.sim.env import CONTROL_HZ, LiberoEnv, find_task, render_mode, rig_env
from fourdvla.sim.rig import scene_rig
from fourdvla.sim.rollout import render_states, rollout

NOOP_THRESHOLD = 1e-4


def libero_episode(env, states, actions, steps, success: bool, **metadata) -> Episode:
    """The episode of ``states`` (T, S), each rendered with ``env``'s cameras, and the project
    ``actions`` (T, 7) taken from them. ``steps`` (T,): each state's control step from the
    episode's start (timestamps are steps / CONTROL_HZ seconds). ``metadata`` adds to the facts
    every LIBERO episode records."""
    frames, proprio = render_states(env, states)
    return Episode(
        instruction=env.instruction,
        actions=np.asarray(actions, dtype=np.float32),
        cameras=frames,
        timestamps=np.asarray(steps) / CONTROL_HZ,
        proprio=proprio,
        metadata={
            "simulator": "LIBERO (robosuite 1.4, MuJoCo)",
            "robot": "franka_panda",
            "suite": env.suite,
            "task": env.task_index,
            "success": bool(success),
            "control_hz": CONTROL_HZ,
            "action_units": "LIBERO OSC_POSE controller units",
            "action_rotation": "rotvec",  # OSC_POSE's rotation delta is an axis-angle vector
            "image_orientation": "vertical flip of MuJoCo's render (geometrically correct)",
            # how it was rendered (LiberoEnv): train and test must render alike
            "antialias": env.antialias,
            "reflections": env.reflections,
            "render_mode": render_mode(env.antialias, env.reflections),
            **metadata,
        },
        extras={"states": np.asarray(states), "model_xml": np.bytes_(env.model_xml())},
    )


def _simulator(
    resources: Resources, suite, task, cameras, rig, height, width, render=(True, True), views=None
):
    """The worker's simulator for these cameras, kept while they stay the same; ``render`` is
    the render mode's (antialias, reflections); ``views`` (``RandomViews``) adds its cameras,
    which each job then poses. It resets in place (``hard_reset=False``): recording and
    re-rendering set every state themselves."""
    antialias, reflections = render
    key = (suite, task, tuple(cameras), tuple(rig), height, width, render, views)
    options = {
        "height": height,
        "width": width,
        "hard_reset": False,
        "antialias": antialias,
        "reflections": reflections,
    }
    if views is None:
        return resources.get("env", key, lambda: rig_env(suite, task, cameras, rig, **options))
    names = (*cameras, *views.names())
    # Posed anywhere for now: each episode moves them to its own draw (``record``).
    placeholder = views.draw(LIBERO_TABLETOP_RIG, "placeholder")
    return resources.get(
        "env",
        key,
        lambda: LiberoEnv(suite, task, cameras=names, extra_cameras=placeholder, **options),
    )


# ------------------------------------------------------------------------ recorded episodes


@dataclass(frozen=True)
class RecordJob:
    """One episode to record.

    Attributes:
        suite / task / init_state / seed: which LIBERO episode.
        out: the episode store's folder (created if needed).
        cameras: camera names to render; rig: MV-Bench azimuths to add as cameras ``mv_<az>``.
        height / width: image size in pixels.
        antialias / reflections: the render mode (``LiberoEnv``; both False: the fast mode).
        views: cameras drawn at random around the scene's rig for this episode (named
            ``pv_0``, ...; the draw is the job's name's), rendered beside ``cameras``.
        actions: (T, 7) project actions to replay instead of running the expert.
        keep_failed: also store expert rollouts that fail the task (dropped by default).
    """

    suite: str
    task: int
    init_state: int
    out: str
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    rig: tuple[int, ...] = ()
    height: int = 128
    width: int = 128
    antialias: bool = True
    reflections: bool = True
    views: RandomViews | None = None
    seed: int = 0
    actions: np.ndarray | None = field(default=None, compare=False)
    keep_failed: bool = False

    @property
    def name(self) -> str:
        return f"{self.suite}_task{self.task:02d}_init{self.init_state:02d}"


def record(job: RecordJob, resources: Resources | None = None) -> dict:
    """Record one episode into its store. Returns the row: ``present`` when the store has it,
    ``skipped`` for an expert rollout that failed (unless ``keep_failed``), else ``written``,
    with the episode's ``name`` (and ``success``, ``steps`` when it ran). ``resources`` keeps
    the simulator and the store for the next job (closed at the end when not given)."""
    if resources is None:
        with Resources() as resources:
            return record(job, resources)
    store = resources.get("store", job.out, lambda: EpisodeStore(job.out, create=True))
    if job.name in store:
        differ = recorded_otherwise(store, job)
        if differ:
            reason = f"the store holds {job.name} recorded otherwise ({differ}); use another store"
            return row("failed", reason, name=job.name)
        return row("present", name=job.name)
    render = (job.antialias, job.reflections)
    env = _simulator(
        resources,
        job.suite,
        job.task,
        job.cameras,
        job.rig,
        job.height,
        job.width,
        render,
        job.views,
    )
    drawn = {}
    if job.views is not None:  # this episode's own views, recorded with it
        specs = job.views.draw(scene_rig(env), job.name)
        env.move_cameras(specs)
        # per camera: position and look-at point (world frame, metres), vertical fov (degrees)
        drawn = {"views": {v.name: [*v.position, *v.target, v.fovy] for v in specs}}
    episode = rollout(env, job.init_state, job.seed, job.actions)
    steps = len(episode.actions)
    if not episode.success and job.actions is None and not job.keep_failed:
        reason = "the expert's rollout failed the task"
        return row("skipped", reason, name=job.name, success=False, steps=steps)
    store.write(
        job.name,
        libero_episode(
            env,
            episode.states,
            episode.actions,
            np.arange(steps),
            episode.success,
            source="replay" if job.actions is not None else "fourdvla.sim.expert",
            init_state=job.init_state,
            seed=job.seed,
            **drawn,
        ),
    )
    return row("written", name=job.name, success=bool(episode.success), steps=steps)


def recorded_otherwise(store: EpisodeStore, job: RecordJob) -> str:
    """How an episode already in the store differs from ``job`` in what its frames look like
    (render mode, image size): episodes of one store must render alike ("" if they do)."""
    with EpisodeReader(store.path(job.name)) as reader:
        metadata = reader.metadata
    want = render_mode(job.antialias, job.reflections)
    # An episode recorded before reflections were a choice rendered them.
    have = metadata.get("render_mode") or render_mode(metadata.get("antialias", True))
    differ = [f"render mode {have} (now {want})"] if have != want else []
    sizes = {tuple(size) for size in store.index[job.name]["cameras"].values()}
    if sizes != {(job.height, job.width)}:
        differ.append(f"size {sorted(sizes)} (now {(job.height, job.width)})")
    return ", ".join(differ)


def record_all(
    jobs: Sequence[RecordJob],
    workers: int = 1,
    progress: bool = True,
    backend: Backend = LOCAL,
) -> list[dict]:
    """Record many episodes over ``workers`` of ``backend`` (local: processes, 0 this one) with
    a progress bar. Returns the rows in job order (``record``'s, or ``failed`` with the
    reason)."""
    jobs = list(jobs)
    stores = sorted({job.out for job in jobs})
    for root in stores:  # create each store once, before the workers race
        EpisodeStore(root, create=True)

    def successes(rows):
        ran = [r for r in rows if "success" in r]
        return {"success": f"{sum(r['success'] for r in ran)}/{len(ran)}"}

    return run(
        record,
        jobs,
        workers,
        describe=lambda job: {"name": job.name},
        progress=progress,
        desc="episodes",
        postfix=successes,
        backend=backend,
        shared=stores,
    )


# --------------------------------------------------------------------------- LIBERO demos


@dataclass(frozen=True)
class DemoFile:
    """Where a LIBERO demo file's task lives."""

    path: str
    suite: str
    task: int
    demos: tuple[str, ...]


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
    import h5py  # the sim extra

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
    """Re-render one demo. Returns (Episode or None, reason it was dropped or None, no-ops).
    Raises ValueError, naming the demo, when its arrays are inconsistent."""
    import h5py  # the sim extra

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
    success = env.success()
    if not success and not keep_failed:
        return None, "replay fails the task", 0
    keep = ~noop_mask(actions)
    if not keep.any():
        return None, "only no-op actions", len(actions)
    episode = libero_episode(
        env,
        states[keep],
        np.stack([env.from_libero_action(a) for a in actions[keep]]),
        np.flatnonzero(keep),  # the original times, with gaps where no-ops were
        success,
        source="libero demo",
        file=str(demo_file.path),
        demo=demo,
        noops_removed=int((~keep).sum()),
    )
    return episode, None, int((~keep).sum())


@dataclass(frozen=True)
class RenderJob:
    """One demo of a file to render into ``store`` with these cameras and size."""

    demo_file: DemoFile
    demo: str
    store: str
    cameras: tuple[str, ...]
    rig: tuple[int, ...]
    height: int
    width: int
    keep_failed: bool = False

    @property
    def name(self) -> str:
        return episode_name(self.demo_file, self.demo)


def render_demo(job: RenderJob, resources: Resources) -> dict:
    """Re-render one demo into its store. Returns the row: ``present``, ``skipped`` with the
    reason it was dropped, or ``written`` with its ``steps`` and ``noops_removed``."""
    store = resources.get("store", job.store, lambda: EpisodeStore(job.store))
    if job.name in store:
        return row("present", name=job.name)
    demo_file = job.demo_file
    env = _simulator(
        resources, demo_file.suite, demo_file.task, job.cameras, job.rig, job.height, job.width
    )
    try:
        episode, reason, noops = convert_demo(env, job.demo_file, job.demo, job.keep_failed)
    except ValueError as exc:  # a malformed demo: dropped, named
        return row("skipped", str(exc), name=job.name)
    if episode is None:
        return row("skipped", reason, name=job.name)
    store.write(job.name, episode)
    return row("written", name=job.name, steps=len(episode), noops_removed=noops)


def convert(
    paths: Sequence[str | Path],
    store_root: str | Path,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    rig: Sequence[int] = (),
    height: int = 128,
    width: int = 128,
    workers: int = 1,
    keep_failed: bool = False,
    progress: bool = True,
    backend: Backend = LOCAL,
) -> dict:
    """Convert LIBERO demo files into the episode store over ``workers`` of ``backend`` (the
    demo files, too, on a filesystem every node sees). Returns the report: per-demo rows,
    counts of written / already present / dropped demos (skipped or failed; ``failed`` counts
    those apart), the drop reasons, no-ops removed."""
    EpisodeStore(store_root, create=True)
    refused, jobs = [], []
    for path in paths:
        try:
            demo_file = open_demo_file(path)
        except ValueError as exc:
            refused.append(row("skipped", str(exc), name=str(path)))
            continue
        options = dict(cameras=tuple(cameras), rig=tuple(rig), height=height, width=width)
        jobs += [
            RenderJob(demo_file, demo, str(store_root), **options, keep_failed=keep_failed)
            for demo in demo_file.demos
        ]
    rows = refused + run(
        render_demo,
        jobs,
        workers,
        describe=lambda job: {"name": job.name},
        progress=progress,
        desc="demos",
        initial=len(refused),
        backend=backend,
        shared=[store_root],
    )
    status = Counter(r["status"] for r in rows)
    dropped = [r for r in rows if r["status"] in ("skipped", "failed")]
    return {
        "written": status["written"],
        "present": status["present"],
        "dropped": len(dropped),
        "failed": status["failed"],
        "drop_reasons": dict(Counter(r["reason"] for r in dropped)),
        "noops_removed": sum(r.get("noops_removed", 0) for r in rows),
        "demos": rows,
    }
