"""Episodes over worker processes, resumable.

Each worker (``fourdvla.jobs``) keeps one simulator while the task and cameras stay the same. On
the per-worker path each worker loads the checkpoint once; on the batched path (the default on
a GPU) the evaluating process holds the one model and answers every worker's steps, batched
(``fourdvla.eval.batched``); with ``server`` a policy server does (``fourdvla.eval.remote``).

Each finished episode is appended to ``episodes.jsonl`` at once, so an interrupted evaluation
resumes and skips what is done; an episode that crashes is recorded with its error and counted
apart (``n_crashed``), the run goes on, and a resumed evaluation runs it again.
``settings.json`` holds what the stored episodes depend on (the checkpoint's hash, resolution,
step limit, chunk execution, reset mode, the device's kind and the dtype); resuming with other
settings is refused. Episodes that never ran (the checkpoint failed to load, a worker died) are
left for the next run.
"""

from __future__ import annotations

import contextlib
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
from fourdvla.eval.batched import HostAddress, ModelHost, hosted_policy
from fourdvla.eval.remote import RemotePolicy, served_model
from fourdvla.eval.rollout import EvalJob, crashed_record, run_episode
from fourdvla.hardware import resolve_dtype, runtime_dtype
from fourdvla.jobs import LOCAL, Backend, Resources, error_reason, row, run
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
        videos_per_task: rollout videos kept per task.
        device: where the model runs ("cpu", "cuda", "cuda:N").
        dtype: what it runs in: "float32", "bfloat16", "float16", or "auto": on a GPU bfloat16
            where it has it, float16 otherwise (``hardware.resolve_dtype``); on the CPU the
            checkpoint's own dtype, float32 for half precision on a CPU without bf16 units
            (``hardware.runtime_dtype``).
        batched: one model in this process answers every simulator worker's steps, batched
            (``fourdvla.eval.batched``); False: each worker loads its own; None: batched on a
            GPU, per worker on the CPU.
        extra: facts added to the report's protocol.
        server: a policy server's ws:// URI that runs the model instead of ``checkpoint``
            (``fourdvla.eval.remote``; the server names its checkpoint in the report, and its
            device and dtype are its own).
        api_key: the server's API key ("": $FOURDVLA_API_KEY, where the workers run).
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
    dtype: str = "auto"
    batched: bool | None = None
    extra: dict = field(default_factory=dict)
    server: str = ""
    api_key: str = field(default="", repr=False)

    def __post_init__(self):  # paths as strings: they go into JSON reports
        object.__setattr__(self, "checkpoint", str(self.checkpoint))
        object.__setattr__(self, "out", str(self.out))
        try:
            torch.device(self.device)
        except RuntimeError as exc:
            raise ValueError(f"device: {self.device!r} is not a torch device ({exc})") from None
        if self.dtype != "auto":
            resolve_dtype(self.dtype)  # ValueError naming the choices
        if self.server and (self.device, self.dtype, self.batched) != ("cpu", "auto", None):
            raise ValueError(
                "server: the model runs in the server, on its own device and dtype; leave "
                "device, dtype and batched unset"
            )

    @property
    def inference(self) -> str:
        """Which path runs the model: "server", "batched" or "per-worker"."""
        if self.server:
            return "server"
        batched = self.batched
        if batched is None:
            batched = torch.device(self.device).type == "cuda"
        return "batched" if batched else "per-worker"


def stored_dtype(checkpoint: str | Path) -> torch.dtype | None:
    """The dtype a checkpoint's weights are stored in (read from the safetensors header); None
    where they cannot be read (loading them then fails, saying why)."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(Path(checkpoint) / "model.safetensors"), "pt") as f:
            stored = f.get_slice("action_query").get_dtype()
    except (OSError, SafetensorError):
        return None
    names = {"F32": torch.float32, "BF16": torch.bfloat16, "F16": torch.float16}
    return names.get(stored, torch.float32)


def inference_dtype(settings: EvalSettings) -> torch.dtype | None:
    """The dtype the model runs in (``EvalSettings.dtype``; None: the checkpoint's, unreadable)."""
    if settings.dtype != "auto":
        return resolve_dtype(settings.dtype)
    if torch.device(settings.device).type == "cpu":  # as evaluations ran before the setting
        return runtime_dtype(stored_dtype(settings.checkpoint), settings.device)
    return resolve_dtype("auto", settings.device)


def dtype_name(dtype: torch.dtype | None) -> str:
    return "unknown" if dtype is None else str(dtype).removeprefix("torch.")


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
        served = served_model(settings.server, settings.api_key or None)
        return {"checkpoint": served.checkpoint, "checkpoint_sha256": served.checkpoint_sha256}
    return {
        "checkpoint": settings.checkpoint,
        "checkpoint_sha256": checkpoint_hash(settings.checkpoint),
    }


def settings_fingerprint(settings: EvalSettings) -> dict:
    """What an episode's result depends on besides its job key (a server's device and dtype
    are its own)."""
    here = {}
    if not settings.server:
        here = {
            "device": torch.device(settings.device).type,
            "dtype": dtype_name(inference_dtype(settings)),
        }
    return {
        "checkpoint_sha256": model_identity(settings)["checkpoint_sha256"],
        "height": settings.height,
        "width": settings.width,
        "max_steps": settings.max_steps,
        "execute": settings.execute,
        "hard_reset": settings.hard_reset,
        "antialias": settings.antialias,
        "reflections": settings.reflections,
        **here,
    }


# Settings added after evaluations were stored: a stored fingerprint without one ran with this.
ADDED_SETTINGS = {"reflections": True, "device": "cpu"}


def added_settings(settings: EvalSettings) -> dict:
    """``ADDED_SETTINGS`` and the dtype an evaluation stored without one ran in: the
    checkpoint's on the CPU."""
    if settings.server:
        return ADDED_SETTINGS
    dtype = runtime_dtype(stored_dtype(settings.checkpoint), "cpu")
    return {**ADDED_SETTINGS, "dtype": dtype_name(dtype)}


def _check_settings(out: Path, fingerprint: dict, has_episodes: bool, added: dict) -> None:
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
            if stored.get(k, added.get(k)) != v
        ]
        if differ:
            raise ValueError(
                f"out: {out} holds episodes run with other settings: {', '.join(differ)}; "
                "use another --out"
            )
    write_atomic(path, json.dumps(fingerprint, indent=2))  # never a half-written fingerprint


def load_model(settings: EvalSettings) -> FourDVLA:
    """The checkpoint's model on the settings' device, in their dtype."""
    dtype = inference_dtype(settings)
    return FourDVLA.from_pretrained(settings.checkpoint, dtype=dtype, device=settings.device)


def _load_policy(settings: EvalSettings, host: HostAddress | None):
    if settings.server:
        return RemotePolicy(
            settings.server, execute=settings.execute, api_key=settings.api_key or None
        )
    if host is not None:
        return hosted_policy(host, execute=settings.execute)
    torch.set_num_threads(1)  # the workers share the cores
    return FourDVLAPolicy(load_model(settings), execute=settings.execute)


def _evaluate(
    item: tuple[EvalJob, str | None],
    resources: Resources,
    settings: EvalSettings,
    host: HostAddress | None = None,
):
    """One episode in a worker. The row: ``written`` with its ``record``, a crashed episode's
    too; the job fails (it did not run) only when the checkpoint cannot be loaded (or the
    model host reached)."""
    job, video = item
    source = settings.server or settings.checkpoint
    policy = resources.get("policy", source, lambda: _load_policy(settings, host))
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


def _todo(jobs: Sequence[EvalJob], settings: EvalSettings, done: dict) -> list[tuple]:
    """The jobs without a record, each with its video path (or None): the first init states and
    seeds of each task and camera set get videos."""
    first = {}
    for job in jobs:
        first.setdefault((job.suite, job.task, job.camera_map), []).append(job.key)
    videos = {k for keys in first.values() for k in keys[: settings.videos_per_task]}
    return [
        (job, _video_path(settings, job) if job.key in videos else None)
        for job in jobs
        if job.key not in done
    ]


def _open_host(settings: EvalSettings, todo: list) -> tuple[ModelHost | None, str | None]:
    """The batched path's model host (None on the other paths, or with nothing to do), or why
    the model cannot be loaded: then, as when no worker can load it, no episode runs."""
    if settings.inference != "batched" or not todo:
        return None, None
    try:
        return ModelHost(load_model(settings)), None
    except Exception as exc:  # noqa: BLE001 - reported as the reason the episodes did not run
        return None, error_reason(exc)


def run_jobs(
    jobs: Sequence[EvalJob],
    settings: EvalSettings,
    workers: int = 1,
    progress: bool = True,
    backend: Backend = LOCAL,
) -> tuple[list[dict], list[str], dict | None]:
    """Run what ``episodes.jsonl`` does not have yet, on ``backend``'s workers. Returns the
    records of the episodes done (in job order), why the others did not run (each reason with
    its count; the jobs without a record are run again on resume) and, on the batched path,
    what the model host did (``batched.HostStats``; None otherwise). Only this process writes
    ``episodes.jsonl``: the workers' records come back to it, from any node."""
    if backend.kind == "ray" and settings.inference == "batched":
        raise ValueError(
            "batched: the model host listens on this machine only; on Ray serve the model "
            "from an actor instead (model_gpus, --model-gpus)"
        )
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    done_file = out / EPISODES_FILE
    done = _stored_records(done_file)
    _check_settings(out, settings_fingerprint(settings), bool(done), added_settings(settings))
    todo = _todo(jobs, settings, done)
    host, unloaded = _open_host(settings, todo)
    with host or contextlib.nullcontext(), open(done_file, "a") as f:

        def store(result: dict) -> None:
            if result["status"] == "written":
                f.write(json.dumps(result["record"]) + "\n")
                f.flush()
                os.fsync(f.fileno())
                done[result["key"]] = result["record"]

        if unloaded:
            rows = [row("failed", unloaded, key=job.key) for job, _ in todo]
        else:
            rows = run(
                partial(_evaluate, settings=settings, host=host and host.address),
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
                backend=backend,
                shared=[settings.out],
            )
    not_run = Counter(r["reason"] for r in rows if r["status"] == "failed")
    errors = [f"{reason} ({n} episodes did not run)" for reason, n in not_run.items()]
    stats = host.stats.to_dict() if host is not None else None
    return [done[job.key] for job in jobs if job.key in done], errors, stats
