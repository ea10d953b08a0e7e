"""Episodes over worker processes, resumable.

Each worker (``fourdvla.jobs``) loads the checkpoint once and keeps one simulator while the task
and cameras stay the same. Each finished episode is appended to ``episodes.jsonl`` at once, so an
interrupted evaluation resumes and skips what is done; an episode that crashes is recorded with
its error and counted apart (``n_crashed``), the run goes on, and a resumed evaluation runs it
again. ``settings.json`` holds what the stored episodes
depend on (the checkpoint's hash, resolution, step limit, chunk execution, reset mode); resuming
with other settings is refused. Episodes that never ran (the checkpoint failed to load, a worker
died) are left for the next run.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import torch

from fourdvla.durable import write_atomic
from fourdvla.eval.remote import RemotePolicy, served_model
from fourdvla.eval.rollout import EvalJob, crashed_record, run_episode
from fourdvla.jobs import Resources, row, run
from fourdvla.model import FourDVLA
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sim.env import rig_env

EPISODES_FILE = "episodes.jsonl"
SETTINGS_FILE = "settings.json"


@dataclass(frozen=True)
class EvalSettings:
    """What every episode of one evaluation shares.

    Attributes:
        checkpoint: a ``from_pretrained`` folder; out: where episodes and reports go.
        height / width: the rendered image size in pixels.
        hard_reset: rebuild the simulation at every reset (the common protocol).
        max_steps: the step limit after the wait steps (0: the suite's).
        execute: actions of each predicted chunk executed before the next prediction (ACT-style
            open loop; the frames in between still enter the policy's window); 1 re-plans at
            every step.
        antialias / reflections: the render mode (``LiberoEnv``); evaluate as the training
            data was rendered.
        videos_per_task: rollout videos kept per task; device: where the model runs.
        extra: facts added to the report's protocol.
        server: a policy server's ws:// URI that runs the model instead of ``checkpoint``
            (``fourdvla.eval.remote``; the server names its checkpoint in the report).
    """

    checkpoint: str
    out: str
    height: int = 256
    width: int = 256
    hard_reset: bool = True
    max_steps: int = 0
    execute: int = 1
    antialias: bool = True
    reflections: bool = True
    videos_per_task: int = 1
    device: str = "cpu"
    extra: dict = field(default_factory=dict)
    server: str = ""

    def __post_init__(self):  # paths as strings: they go into JSON reports
        object.__setattr__(self, "checkpoint", str(self.checkpoint))
        object.__setattr__(self, "out", str(self.out))


def checkpoint_hash(checkpoint: str | Path) -> str:
    """sha256 of the checkpoint's weights file."""
    weights = Path(checkpoint) / "model.safetensors"
    stat = weights.stat()
    return _file_hash(str(weights.resolve()), stat.st_size, stat.st_mtime_ns)


@functools.cache  # keyed by size and mtime too: an evaluation asks twice, and 4B weights are 8 GB
def _file_hash(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def model_identity(settings: EvalSettings) -> dict:
    """What is evaluated: the checkpoint and its weights' sha256 (a server's, as it says)."""
    if settings.server:
        served = served_model(settings.server)
        return {"checkpoint": served.checkpoint, "checkpoint_sha256": served.checkpoint_sha256}
    return {
        "checkpoint": settings.checkpoint,
        "checkpoint_sha256": checkpoint_hash(settings.checkpoint),
    }


def settings_fingerprint(settings: EvalSettings) -> dict:
    """What an episode's result depends on besides its job key."""
    return {
        "checkpoint_sha256": model_identity(settings)["checkpoint_sha256"],
        "height": settings.height,
        "width": settings.width,
        "max_steps": settings.max_steps,
        "execute": settings.execute,
        "hard_reset": settings.hard_reset,
        "antialias": settings.antialias,
        "reflections": settings.reflections,
    }


# Settings added after evaluations were stored: a stored fingerprint without one ran with this.
ADDED_SETTINGS = {"reflections": True}


def _check_settings(out: Path, fingerprint: dict, has_episodes: bool) -> None:
    """Refuse to resume episodes produced under other settings; then record the settings."""
    path = out / SETTINGS_FILE
    if has_episodes:
        if not path.exists():
            raise ValueError(
                f"out: {out} has {EPISODES_FILE} but no {SETTINGS_FILE} to tell which checkpoint "
                "and settings produced them; use another --out"
            )
        stored = json.loads(path.read_text())

        def show(value):  # a hash's first 12 digits are enough to tell two apart
            return value[:12] if isinstance(value, str) and len(value) == 64 else value

        differ = [
            f"{k} {show(stored.get(k))!r} (now {show(v)!r})"
            for k, v in fingerprint.items()
            if stored.get(k, ADDED_SETTINGS.get(k)) != v
        ]
        if differ:
            raise ValueError(
                f"out: {out} holds episodes run with other settings: {', '.join(differ)}; "
                "use another --out"
            )
    write_atomic(path, json.dumps(fingerprint, indent=2))  # never a half-written fingerprint


def _load_policy(settings: EvalSettings) -> FourDVLAPolicy | RemotePolicy:
    if settings.server:
        return RemotePolicy(settings.server, execute=settings.execute)
    torch.set_num_threads(1)  # the workers share the cores
    model = FourDVLA.from_pretrained(settings.checkpoint, device=settings.device)
    return FourDVLAPolicy(model, execute=settings.execute)


def _evaluate(item: tuple[EvalJob, str | None], resources: Resources, settings: EvalSettings):
    """One episode in a worker. The row: ``written`` with its ``record``, a crashed episode's
    too; the job fails (it did not run) only when the checkpoint cannot be loaded."""
    job, video = item
    source = settings.server or settings.checkpoint
    policy = resources.get("policy", source, lambda: _load_policy(settings))
    try:
        env = resources.get(
            "env",
            (job.suite, job.task, job.camera_map, job.rig),
            lambda: rig_env(
                job.suite,
                job.task,
                [camera for _, camera in job.camera_map],
                job.rig,
                height=settings.height,
                width=settings.width,
                hard_reset=settings.hard_reset,
                antialias=settings.antialias,
                reflections=settings.reflections,
            ),
        )
        record = run_episode(env, policy, job, settings.max_steps, video and Path(video))
    except Exception as exc:  # noqa: BLE001 - a crashed episode is a failure, not the end
        resources.discard("env")  # it may be broken: free its renderer, build a new one
        record = crashed_record(job, exc)
    return row("written", key=job.key, record=record)


def _video_path(settings: EvalSettings, job: EvalJob) -> str:
    name = job.key.replace("/", "_").replace(",", "_").replace("=", "-")
    return str(Path(settings.out) / "videos" / f"{name}.mp4")


def _stored_records(path: Path) -> dict[str, dict]:
    """The finished episodes of ``episodes.jsonl``; a crashed episode is not finished, so a
    re-run (after its cause is fixed) runs it again, and its later record wins."""
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a crash: run that episode again
                continue
            if "error" in record:
                done.pop(record["key"], None)
            else:
                done[record["key"]] = record
    return done


def run_jobs(
    jobs: Sequence[EvalJob], settings: EvalSettings, workers: int = 1, progress: bool = True
) -> tuple[list[dict], list[str]]:
    """Run what ``episodes.jsonl`` does not have yet. Returns the records of the episodes done
    (in job order) and why the others did not run (each reason with its count); the jobs
    without a record are run again on resume."""
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    done_file = out / EPISODES_FILE
    done = _stored_records(done_file)
    _check_settings(out, settings_fingerprint(settings), has_episodes=bool(done))
    first = {}  # the first (init state, seed) of each task and camera set gets a video
    for job in jobs:
        first.setdefault((job.suite, job.task, job.camera_map), []).append(job.key)
    videos = {k for keys in first.values() for k in keys[: settings.videos_per_task]}
    todo = [
        (job, _video_path(settings, job) if job.key in videos else None)
        for job in jobs
        if job.key not in done
    ]
    with open(done_file, "a") as f:

        def store(result: dict) -> None:
            if result["status"] == "written":
                f.write(json.dumps(result["record"]) + "\n")
                f.flush()
                os.fsync(f.fileno())
                done[result["key"]] = result["record"]

        rows = run(
            partial(_evaluate, settings=settings),
            todo,
            workers,
            describe=lambda item: {"key": item[0].key},
            progress=progress,
            desc="episodes",
            initial=len(jobs) - len(todo),
            postfix=lambda _: {
                "success": f"{sum(r['success'] for r in done.values())}/{len(done)}"
            },
            on_row=store,
        )
    not_run = Counter(r["reason"] for r in rows if r["status"] == "failed")
    errors = [f"{reason} ({n} episodes did not run)" for reason, n in not_run.items()]
    return [done[job.key] for job in jobs if job.key in done], errors
