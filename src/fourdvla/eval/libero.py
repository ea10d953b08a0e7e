"""Closed-loop evaluation in LIBERO, and what every evaluation shares (MV-Bench's too,
``eval.mvbench``): the checkpoint resolved once, the model's config read, the episodes run and
``eval_info.json`` written.

The protocol: for each task, init state and seed, a reset (hard, by default, as the common
protocol does), 10 wait steps, then the policy until success or the suite's step limit
(``fourdvla.eval.rollout``). Episodes run in parallel worker processes, or Ray actors, and
resume (``fourdvla.eval.runner``); with ``Backend.model_gpus`` one Ray actor on a GPU node serves
the model to simulator workers on CPU nodes (``fourdvla.eval.cluster``). The results go to
``eval_info.json`` (``fourdvla.eval.report``).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from fourdvla.durable import write_atomic
from fourdvla.eval.remote import ServedModel, served_model
from fourdvla.eval.report import (
    protocol,
    summarise,
)
from fourdvla.eval.rollout import EvalJob
from fourdvla.eval.runner import EvalSettings, run_jobs
from fourdvla.jobs import LOCAL, Backend
from fourdvla.model import FourDVLAConfig
from fourdvla.model.hub import resolve_checkpoint
from fourdvla.policy import check_execute
from fourdvla.sim.env import suite_tasks

INFO_FILE = "eval_info.json"


def evaluate_libero(
    settings: EvalSettings,
    suite: str = "libero_spatial",
    tasks: Sequence[int] | None = None,
    init_states: Sequence[int] = range(50),
    seeds: Sequence[int] = (0, 1, 2),
    workers: int = 1,
    progress: bool = True,
    backend: Backend = LOCAL,
) -> dict:
    """Evaluate ``settings.checkpoint`` (or the model of ``settings.server``) on LIBERO (every
    task of ``suite`` unless ``tasks``) into ``settings.out``, over ``workers`` of
    ``backend``; writes eval_info.json and returns it."""
    settings = local_settings(settings)
    config = model_config(settings)
    tasks = list(range(len(suite_tasks(suite)))) if tasks is None else list(tasks)
    camera_map = tuple((v, v) for v in config.views)
    jobs = [EvalJob(suite, t, i, s, camera_map) for s in seeds for t in tasks for i in init_states]
    return run_evaluation(jobs, settings, config, workers, progress, backend)


def local_settings(settings: EvalSettings) -> EvalSettings:
    """The settings with a Hub repository id as checkpoint replaced by its cached snapshot
    (``hub.resolve_checkpoint``, revision main), once: the workers load that folder and the
    results name its weights' sha256."""
    if settings.server or not settings.checkpoint:
        return settings
    return replace(settings, checkpoint=str(resolve_checkpoint(settings.checkpoint)))


def model_config(settings: EvalSettings) -> FourDVLAConfig | ServedModel:
    """The evaluated model's views and chunk: the checkpoint's config, or the server's word."""
    if settings.server:
        return served_model(settings.server, settings.api_key or None)
    path = Path(settings.checkpoint)
    missing = [f for f in ("config.json", "model.safetensors") if not (path / f).exists()]
    if missing:
        raise ValueError(f"checkpoint: {path} is missing {', '.join(missing)}")
    return FourDVLAConfig.load(path / "config.json")


def run_evaluation(
    jobs, settings: EvalSettings, config, workers: int, progress: bool, backend: Backend = LOCAL
):
    """Run the jobs and write eval_info.json; an ``execute`` the model cannot do is refused
    before any worker starts."""
    check_execute(settings.execute, config.chunk)
    with _placed(settings, backend, workers) as settings:
        tick = time.perf_counter()
        records, worker_errors, host = run_jobs(jobs, settings, workers, progress, backend)
        finished = {r["key"] for r in records}
        missing = [job.key for job in jobs if job.key not in finished]
        facts = protocol(settings, jobs)
        if host is not None:
            facts["model_host"] = host  # this run's batches (a resumed one's own)
        info = summarise(records, facts, time.perf_counter() - tick, missing, worker_errors)
    write_atomic(Path(settings.out) / INFO_FILE, json.dumps(info, indent=2))
    return info


def _placed(settings: EvalSettings, backend: Backend, workers: int):
    """A context giving the settings with the model where ``backend`` puts it: served from a
    Ray actor on a GPU node (``model_gpus``), or loaded by every worker (as they are)."""
    if backend.model_gpus is None:
        return contextlib.nullcontext(settings)
    if settings.server:
        raise ValueError(f"model_gpus: the model is served at {settings.server} already")
    from fourdvla.eval.cluster import served_on_ray  # the ray extra

    return served_on_ray(settings, backend, workers)
