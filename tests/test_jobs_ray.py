"""The job runner on Ray: a local cluster of 2 CPUs started here gives the local pool's rows,
keeps resources per worker, runs again a job whose worker was killed, finishes a shard whose
worker died, and leaves no Ray process behind."""

import json
import os
import subprocess
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="needs the ray extra")

from helpers import small_model
from job_work import Converter, Unpicklable, kill_once, raise_on, two_rows, use_env, where

from fourdvla.cli import main
from fourdvla.data.shards import plan_shards, read_manifest, run_sharded, verify
from fourdvla.jobs import Backend, ray_pool, run

RAY = Backend("ray", retries=1)


def descendants() -> dict[int, str]:
    """The live processes under this one, with their command lines (``ps`` itself excepted)."""
    ps = subprocess.run(["ps", "-eo", "pid=,ppid=,stat=,args="], capture_output=True, text=True)
    children: dict[int, list[tuple[int, str]]] = {}
    for line in ps.stdout.splitlines():
        pid, ppid, stat, args = line.split(maxsplit=3)
        if not stat.startswith("Z") and not args.startswith("ps "):  # a zombie has exited
            children.setdefault(int(ppid), []).append((int(pid), args))
    found, todo = {}, [os.getpid()]
    while todo:
        for child, args in children.get(todo.pop(), []):
            found[child] = args
            todo.append(child)
    return found


@pytest.fixture(scope="module")
def cluster():
    """A local Ray cluster (this machine only, 2 CPUs) for the module's tests; after it is shut
    down, none of its processes may be left."""
    ray.init(num_cpus=2, **ray_pool.init_options(RAY))
    try:
        yield
    finally:
        # Ray's: its servers, agents and workers (not the local pool's resource tracker).
        started = {pid for pid, args in descendants().items() if "ray" in args.lower()}
        ray.shutdown()
        deadline = time.time() + 30
        while (left := started & set(descendants())) and time.time() < deadline:
            time.sleep(0.2)
        assert started and not left, f"Ray processes left behind: {sorted(left)}"


def describe(job):
    return {"job": job}


@pytest.mark.slow  # a pool of actors started per run: seconds each on 2 busy cores
def test_ray_workers_give_the_local_pools_rows(cluster):
    jobs = ["a", "raise", "b", "c"]
    local = run(raise_on, jobs, workers=2, describe=describe, progress=False)
    assert run(raise_on, jobs, workers=2, describe=describe, progress=False, backend=RAY) == local
    assert [r["status"] for r in local] == ["written", "failed", "written", "written"]
    halves = run(two_rows, ["a", "b"], workers=2, progress=False, backend=RAY)
    assert halves == run(two_rows, ["a", "b"], workers=0, progress=False)
    rows = run(where, range(4), workers=2, progress=False, backend=RAY)
    assert [r["job"] for r in rows] == [0, 1, 2, 3]  # job order, whoever finished first
    assert os.getpid() not in {r["pid"] for r in rows}
    # 0 workers on Ray: one per CPU of the cluster.
    assert len({r["pid"] for r in run(where, range(6), 0, progress=False, backend=RAY)}) <= 2


@pytest.mark.slow
def test_resources_are_kept_by_each_ray_worker(cluster):
    rows = run(use_env, ["x", "x", "y", "y", "x"], workers=1, progress=False, backend=RAY)
    assert [r["serial"] for r in rows] == [1, 1, 2, 2, 3]  # counted in the actor
    rows = run(use_env, ["x", "raise-x", "x", "y"], workers=1, progress=False, backend=RAY)
    assert [r["status"] for r in rows] == ["written", "failed", "written", "written"]
    assert [r.get("serial") for r in rows] == [1, None, 2, 3]  # rebuilt after the failure


def test_a_killed_worker_restarts_and_its_job_runs_again(cluster, tmp_path, capsys):
    work = partial(kill_once, folder=str(tmp_path))
    rows = run(work, ["a", "die-once", "b"], 2, describe=describe, progress=False, backend=RAY)
    assert [(r["job"], r["status"]) for r in rows] == [
        ("a", "written"),
        ("die-once", "written"),
        ("b", "written"),
    ]
    assert "retries" not in rows[0] and "retries" not in rows[2]
    [death] = rows[1]["retries"]  # it died once, then ran to its end on a restarted worker
    assert death.startswith("worker process died (Actor")
    err = capsys.readouterr().err
    assert f"job 1: {death}; running it again (1 of 1)" in err


@pytest.mark.slow  # three workers killed and restarted: about a minute on 2 busy cores
def test_a_job_that_kills_every_worker_fails_after_its_retries(cluster, tmp_path):
    work = partial(kill_once, folder=str(tmp_path))
    rows = run(work, ["a", "die", "b"], workers=2, describe=describe, progress=False, backend=RAY)
    assert [r["status"] for r in rows] == ["written", "failed", "written"]
    # As the local pool reports a dead worker, after retries + 1 tries.
    assert rows[1]["reason"].startswith("worker process died (Actor")
    assert rows[1]["reason"].endswith("on each of 2 tries") and len(rows[1]["retries"]) == 1


@pytest.mark.slow
def test_a_shard_whose_worker_died_is_finished_by_its_retry(cluster, tmp_path):
    out = tmp_path / "shards"
    plans = plan_shards(["a", "b", "c", "d", "e"], per_shard=3)
    report = run_sharded(
        plans, out, Converter(tmp_path, kill_at="c"), {}, workers=2, progress=False, backend=RAY
    )
    assert (tmp_path / "killed-c").exists()  # a and b were written before it died
    first = [r for r in report["rows"] if r["shard"] == "shard-00000"]
    assert [(r["name"], r["status"]) for r in first] == [
        ("a", "present"),
        ("b", "present"),
        ("c", "written"),
    ]
    assert all(r["retries"][0].startswith("worker process died") for r in first)
    assert report["complete"] and report["failed"] == 0
    assert read_manifest(out)["episodes"] == 5 and verify(out) == []
    assert not list(out.rglob("*.partial")) and not list(out.glob(".fourdvla-workers-*"))


def test_a_conversion_on_ray_gives_the_local_pools_rows(cluster, tmp_path):
    plans = plan_shards(["a", "b", "bad", "c", "d"], per_shard=2)
    local = run_sharded(plans, tmp_path / "local", Converter(tmp_path), {"v": 1}, progress=False)
    on_ray = run_sharded(
        plans, tmp_path / "ray", Converter(tmp_path), {"v": 1}, 2, progress=False, backend=RAY
    )

    def by_source(report):  # rows in the order they arrived, which differs
        return {**report, "rows": sorted(report["rows"], key=lambda r: r["source"])}

    assert by_source(on_ray) == by_source(local)
    assert local["written"] == 4 and local["skipped"] == 1 and local["complete"]
    manifests = [read_manifest(tmp_path / name) for name in ("local", "ray")]
    assert manifests[0] == manifests[1]


@pytest.mark.slow
def test_workers_that_cannot_start_say_why_and_the_jobs_fail(cluster, tmp_path, monkeypatch):
    rows = run(Unpicklable(), ["a", "b"], 2, describe=describe, progress=False, backend=RAY)
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert rows[0]["reason"].startswith("not run: every worker process died: ")
    assert "no module named fourdvla on this node" in rows[0]["reason"]
    # A node without the shared filesystem does not see the driver's token file.
    (tmp_path / ".seen").touch()
    ray_pool._check_shared({str(tmp_path): ".seen"})
    monkeypatch.setattr(ray_pool, "SHARED_WAIT_S", 0.0)
    with pytest.raises(RuntimeError, match=r"does not see \[.*\]: the folders a run writes"):
        ray_pool._check_shared({str(tmp_path): ".missing"})


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "model"
    small_model(views=("agentview",)).save_pretrained(path)
    return path


@pytest.mark.slow  # three short evaluations, each with its simulators and model: minutes
def test_an_evaluation_on_ray_gives_the_local_pools_episodes(cluster, checkpoint, tmp_path):
    pytest.importorskip("libero.libero", reason="needs the sim extra")
    from fourdvla.eval import EvalSettings, evaluate_libero

    def evaluate(name, **where):
        settings = EvalSettings(
            checkpoint, tmp_path / name, height=48, width=48, hard_reset=False, max_steps=3
        )
        return evaluate_libero(settings, tasks=[0], init_states=[0, 1], seeds=[0], **where)

    local = evaluate("local", workers=0, progress=False)
    on_ray = evaluate("ray", workers=2, progress=False, backend=RAY)
    # The model served from its own actor (no GPU here), the simulators acting through it.
    served = evaluate("served", workers=2, progress=False, backend=replace(RAY, model_gpus=0))

    def episodes(info):
        keep = ("key", "success", "steps", "camera_map")
        return [{k: e[k] for k in keep} for e in info["per_episode"]]

    assert episodes(on_ray) == episodes(local) == episodes(served)
    assert all(info["overall"]["complete"] for info in (local, on_ray, served))
    sha = local["protocol"]["checkpoint_sha256"]
    assert on_ray["protocol"]["checkpoint_sha256"] == served["protocol"]["checkpoint_sha256"] == sha
    protocol = served["protocol"]
    assert protocol["model_server"] == {"ray_actor_gpus": 0, "device": "cpu", "dtype": "float32"}
    assert protocol["inference"] == "server" and protocol["server"].startswith("ws://")
    assert on_ray["protocol"]["inference"] == local["protocol"]["inference"] == "per-worker"
    # The video of each task landed whole, under its name; the token files are gone.
    [video] = on_ray["overall"]["video_paths"]
    assert Path(video).stat().st_size > 0
    assert sorted(p.name for p in (tmp_path / "ray").iterdir()) == sorted(
        p.name for p in (tmp_path / "local").iterdir()
    )
    assert not [p for p in (tmp_path / "ray").rglob(".*")]
    # The folder resumes as any: its settings are the local pool's, nothing is left to run.
    lines = (tmp_path / "ray" / "episodes.jsonl").read_text()
    again = evaluate("ray", workers=0, progress=False)
    assert episodes(again) == episodes(local)
    assert (tmp_path / "ray" / "episodes.jsonl").read_text() == lines


@pytest.mark.slow  # two demo files re-rendered by the simulator, here and on Ray
def test_libero_demos_rerendered_on_ray_as_by_the_local_pool(cluster, tmp_path):
    pytest.importorskip("libero.libero", reason="needs the sim extra")
    from libero_demos import short_demo, write_libero_file

    demo = tmp_path / "pick_up_the_black_bowl_demo.hdf5"
    write_libero_file(demo, "libero_spatial", 0, [(3, short_demo(0)), (5, short_demo(1))])
    common = ["--cameras", "agentview", "--height", "32", "--width", "32", "--workers", "2"]
    common.append("--keep-failed")  # random actions: the replays fail their task
    for name, backend in (("local", []), ("ray", ["--backend", "ray"])):
        out = tmp_path / name
        assert main(["data", "libero-render", str(demo), "--out", str(out), *common, *backend]) == 0
    reports = [
        json.loads((tmp_path / name / "libero_render_report.json").read_text())
        for name in ("local", "ray")
    ]
    assert reports[0] == reports[1] and reports[0]["written"] == 2


def test_the_batched_path_is_refused_on_ray(tmp_path):
    """Its model host listens on one machine's socket: on Ray the model is served by an actor."""
    from fourdvla.eval.runner import EvalSettings, run_jobs

    settings = EvalSettings(tmp_path / "ckpt", tmp_path / "eval", device="cuda")
    with pytest.raises(ValueError, match=r"serve the model from an actor instead \(model_gpus"):
        run_jobs([], settings, backend=RAY)
