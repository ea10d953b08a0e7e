"""The job runner: work in spawned workers, dead workers, resource reuse, rows in job order."""

import os
from functools import partial

import pytest
from job_work import Env, die_on, raise_on, two_rows, use_env, wait_for, where

from fourdvla.jobs import Resources, row, run


def test_work_runs_in_spawned_workers_and_rows_keep_job_order():
    rows = run(where, range(5), workers=2, progress=False)
    assert [r["job"] for r in rows] == [0, 1, 2, 3, 4]
    assert all(r["status"] == "written" and r["reason"] is None for r in rows)
    assert os.getpid() not in {r["pid"] for r in rows}
    here = run(where, range(2), workers=0, progress=False)
    assert {r["pid"] for r in here} == {os.getpid()}


def test_rows_arriving_out_of_order_come_back_in_job_order(tmp_path):
    arrived = []

    def on_row(r):
        arrived.append(r)
        (tmp_path / r["job"]).touch()  # "first" waits for this: it has not arrived before

    rows = run(
        partial(wait_for, folder=str(tmp_path)),
        ["first", "second"],
        workers=2,
        progress=False,
        on_row=on_row,
    )
    assert [r["job"] for r in arrived] == ["second", "first"]
    assert [r["job"] for r in rows] == ["first", "second"]


def test_a_dead_worker_fails_its_job_and_the_others_go_on():
    def describe(job):
        return {"job": job}

    rows = run(die_on, ["a", "die", "b", "c", "d"], workers=2, describe=describe, progress=False)
    assert [(r["job"], r["status"]) for r in rows] == [
        ("a", "written"),
        ("die", "failed"),
        ("b", "written"),
        ("c", "written"),
        ("d", "written"),
    ]
    assert rows[1]["reason"] == "worker process died (exit code 3)"
    # With no worker left, what was never handed out fails too, saying so.
    alone = run(die_on, ["a", "die", "b"], workers=1, describe=describe, progress=False)
    assert [r["status"] for r in alone] == ["written", "failed", "failed"]
    assert alone[2]["reason"] == "not run: every worker process died" and alone[2]["job"] == "b"


@pytest.mark.parametrize("workers", [0, 1])
def test_a_job_that_raises_fails_with_its_reason(workers):
    rows = run(
        raise_on, ["a", "raise", "b"], workers, describe=lambda j: {"job": j}, progress=False
    )
    assert [r["status"] for r in rows] == ["written", "failed", "written"]
    assert rows[1] == {"status": "failed", "reason": "RuntimeError: boom on raise", "job": "raise"}


def test_resources_are_reused_while_the_key_stays_the_same():
    rows = run(use_env, ["x", "x", "y", "y", "x"], workers=1, progress=False)
    assert [r["serial"] for r in rows] == [1, 1, 2, 2, 3]  # counted in the worker process

    Env.made, Env.closed = 0, []
    rows = run(use_env, ["x", "raise-x", "x", "y"], workers=0, progress=False)
    assert [r["status"] for r in rows] == ["written", "failed", "written", "written"]
    assert [r.get("serial") for r in rows] == [1, None, 2, 3]  # rebuilt after the failure
    assert Env.closed == [1, 2, 3]  # the broken one, the replaced one, the last one at the end


def test_resources_close_what_they_replace():
    Env.made, Env.closed = 0, []
    with Resources() as resources:
        first = resources.get("env", "x", lambda: Env("x"))
        assert resources.get("env", "x", lambda: Env("x")) is first
        assert resources.get("store", "s", lambda: "no close method") == "no close method"
        second = resources.get("env", "y", lambda: Env("y"))
        assert Env.closed == [first.serial]
    assert Env.made == 2 and Env.closed == [first.serial, second.serial]


def test_jobs_may_yield_several_rows_and_the_bar_counts_them(capsys):
    rows = run(two_rows, ["a", "b"], workers=0, total=4, desc="halves", initial=1)
    assert [(r["job"], r["part"], r["status"]) for r in rows] == [
        ("a", 0, "written"),
        ("a", 1, "skipped"),
        ("b", 0, "written"),
        ("b", 1, "skipped"),
    ]
    assert rows[1]["reason"] == "the second half is refused"
    assert "5/5" in capsys.readouterr().err  # one row done before, four now


def test_progress_can_be_off(capsys):
    run(two_rows, ["a"], workers=0, progress=False)
    assert capsys.readouterr().err == ""
    run(two_rows, ["a"], workers=0, total=2, desc="halves")
    assert "halves: 100%" in capsys.readouterr().err


def test_unknown_statuses_and_worker_counts_are_refused():
    with pytest.raises(ValueError, match="status: 'done' is not one of"):
        row("done")
    with pytest.raises(ValueError, match="workers: must be >= 0"):
        run(where, [0], workers=-1)
