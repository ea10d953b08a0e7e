"""``fourdvla sim record``: the jobs the command line builds, its summary, and record_all's
stores. The recorded episode itself is checked in test_sim.py."""

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from fourdvla.cli import COMMANDS, parse_options
from fourdvla.cli.sim import record_jobs, record_summary
from fourdvla.data.libero import RecordJob, record, record_all
from fourdvla.data.store import EpisodeStore
from fourdvla.jobs import row


def test_keep_failed_reaches_every_job(tmp_path):
    command = next(c for c in COMMANDS if c.words == ("sim", "record"))
    argv = ["--tasks", "0", "--init-states", "0-1", "--out", str(tmp_path)]
    assert not any(job.keep_failed for job in record_jobs(parse_options(command, argv)))
    jobs = record_jobs(parse_options(command, [*argv, "--keep-failed"]))
    assert len(jobs) == 2 and all(job.keep_failed for job in jobs)


def test_dropped_expert_failures_are_not_counted_as_recorded():
    results = [  # what record_all returns for a kept, a dropped, a present and a crashed episode
        row("written", name="a", success=True, steps=90),
        row("skipped", "the expert's rollout failed the task", name="b", success=False, steps=220),
        row("present", name="c"),
        row("failed", "RuntimeError: boom", name="d"),
    ]
    assert record_summary(results) == (
        "recorded 1 episodes (1 successful), dropped 1 failed expert rollouts, "
        "skipped 1 already present, 1 failed"
    )


def test_one_worker_writes_each_job_into_its_own_store(tmp_path):
    actions = np.zeros((3, 7), dtype=np.float32)
    common = dict(cameras=("agentview",), height=32, width=32, actions=actions)
    jobs = [
        RecordJob("libero_spatial", 0, 0, str(tmp_path / "a"), **common),
        RecordJob("libero_spatial", 0, 1, str(tmp_path / "b"), **common),
    ]
    record(jobs[0])  # a non-empty first store: the one a worker kept for every later job
    results = record_all(jobs, workers=1, progress=False)
    assert [r["status"] for r in results] == ["present", "written"] and results[1]["steps"] == 3
    assert EpisodeStore(tmp_path / "a").names() == ["libero_spatial_task00_init00"]
    assert EpisodeStore(tmp_path / "b").names() == ["libero_spatial_task00_init01"]
