"""MV-Bench: libero_spatial seen from the rig's views (``fourdvla.sim.cameras``), the paper's
multi-view benchmark. The model's primary view is fed a rig view; the results are grouped by
view, with the paper's in-view / cross-view table and a polar plot."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from fourdvla.durable import write_atomic
from fourdvla.eval.libero import INFO_FILE, local_settings, model_config, run_evaluation
from fourdvla.eval.report import azimuth_table, mean_success, polar_plot, view_success
from fourdvla.eval.rollout import EvalJob
from fourdvla.eval.runner import EvalSettings
from fourdvla.jobs import LOCAL, Backend
from fourdvla.sim.cameras import TEST_AZIMUTHS, TRAIN_AZIMUTHS, view_name
from fourdvla.sim.env import suite_tasks


def evaluate_mvbench(
    settings: EvalSettings,
    azimuths: Sequence[int] | None = None,
    tasks: Sequence[int] | None = None,
    init_states: Sequence[int] = range(50),
    seeds: Sequence[int] = (0,),
    workers: int = 1,
    progress: bool = True,
    backend: Backend = LOCAL,
) -> dict:
    """MV-Bench: libero_spatial seen from the rig (every view unless ``azimuths``). The model's
    primary view is fed the rig view ``mv_<azimuth>`` (other views, e.g. the wrist, stay as
    they are). Results are grouped by view; writes the paper's table (``mvbench_table.txt``) and
    a polar plot."""
    settings = local_settings(settings)
    config = model_config(settings)
    suite = "libero_spatial"
    tasks = list(range(len(suite_tasks(suite)))) if tasks is None else list(tasks)
    azimuths = list(azimuths) if azimuths is not None else [*TRAIN_AZIMUTHS, *TEST_AZIMUTHS]
    jobs = []
    for a in azimuths:
        camera_map = ((config.views[0], view_name(a)), *((v, v) for v in config.views[1:]))
        jobs += [
            EvalJob(suite, t, i, s, camera_map, rig=(a,), group=view_name(a))
            for s in seeds
            for t in tasks
            for i in init_states
        ]
    extra = {**settings.extra, "benchmark": "MV-Bench", "azimuths": azimuths}
    info = run_evaluation(jobs, replace(settings, extra=extra), config, workers, progress, backend)
    overall = info["overall"]
    overall["in_view_pc_success"] = mean_success(view_success(info, TRAIN_AZIMUTHS))
    overall["cross_view_pc_success"] = mean_success(view_success(info, tuple(TEST_AZIMUTHS)))
    out = Path(settings.out)
    write_atomic(out / INFO_FILE, json.dumps(info, indent=2))
    write_atomic(out / "mvbench_table.txt", azimuth_table(info) + "\n")
    polar_plot(info, out / "mvbench_polar.png")
    return info
