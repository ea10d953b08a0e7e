"""Closed-loop evaluation on short LIBERO episodes with a tiny (untrained) checkpoint."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from helpers import Logged, randomise_spatial_embedding, small_model

from fourdvla.cli import main
from fourdvla.eval import evaluate_libero, evaluate_mvbench
from fourdvla.eval.rollout import EvalJob, run_episode
from fourdvla.eval.runner import EvalSettings, run_jobs


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "model"
    small_model(views=("agentview",)).save_pretrained(path)
    return path


def test_one_short_episode_per_worker_and_resume(checkpoint, tmp_path):
    out = tmp_path / "eval"
    settings = EvalSettings(checkpoint, out, height=64, width=64, hard_reset=False, max_steps=3)
    info = evaluate_libero(
        settings, tasks=[0], init_states=[0, 1], seeds=[0], workers=2, progress=False
    )
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0
    assert overall["complete"] and overall["n_missing"] == 0 and not overall["worker_errors"]
    assert {"avg_sum_reward", "avg_max_reward", "eval_s", "eval_ep_s", "video_paths"} <= set(
        overall
    )
    assert info["per_task"][0]["task_group"] == "libero_spatial"
    assert info["per_task"][0]["metrics"]["successes"] == [False, False]
    assert "libero_spatial" in info["per_group"]
    protocol = info["protocol"]
    assert protocol["init_states"] == [0, 1] and protocol["seeds"] == [0]
    assert protocol["max_steps"] == {"libero_spatial": 3} and protocol["wait_steps"] == 10
    assert len(protocol["checkpoint_sha256"]) == 64 and "torch" in protocol["packages"]
    assert "vertical flip" in protocol["image_orientation"]
    assert all(e["steps"] == 3 for e in info["per_episode"])
    assert len(overall["video_paths"]) == 1  # one video per task
    assert (out / "eval_info.json").exists()

    # Resume: finished episodes are skipped, new ones run.
    lines = (out / "episodes.jsonl").read_text().splitlines()
    again = evaluate_libero(settings, tasks=[0], init_states=[0, 1, 2], seeds=[0], progress=False)
    assert again["overall"]["n_episodes"] == 3
    new = (out / "episodes.jsonl").read_text().splitlines()
    assert new[:2] == lines and len(new) == 3
    assert json.loads(new[2])["init_state"] == 2

    # Resuming with settings that change results is refused, naming what differs.
    common = dict(tasks=[0], init_states=[0], seeds=[0], progress=False)
    with pytest.raises(ValueError, match=r"height 64 \(now 32\), width 64 \(now 32\)"):
        evaluate_libero(replace(settings, height=32, width=32), **common)
    with pytest.raises(ValueError, match=r"max_steps 3 \(now 4\), hard_reset False \(now True\)"):
        evaluate_libero(replace(settings, max_steps=4, hard_reset=True), **common)
    other = tmp_path / "other"
    model = small_model(views=("agentview",))
    randomise_spatial_embedding(model)
    model.save_pretrained(other)
    with pytest.raises(ValueError, match=r"out: .* other settings: checkpoint_sha256"):
        evaluate_libero(replace(settings, checkpoint=other), **common)
    (out / "settings.json").unlink()  # episodes nobody can vouch for
    with pytest.raises(ValueError, match=r"no settings\.json"):
        evaluate_libero(settings, **common)
    assert (out / "episodes.jsonl").read_text().splitlines() == new


def test_a_crashed_episode_is_counted_apart_and_runs_again_on_resume(checkpoint, tmp_path):
    settings = EvalSettings(
        str(checkpoint), str(tmp_path), height=32, width=32, hard_reset=False, max_steps=2
    )
    jobs = [
        EvalJob("libero_spatial", 0, 0, 0, (("agentview", "no_such_camera"),)),
        EvalJob("libero_spatial", 0, 1, 0, (("agentview", "agentview"),)),
    ]
    records, worker_errors, _ = run_jobs(jobs, settings, workers=1, progress=False)
    assert not worker_errors
    assert "no_such_camera" in records[0]["error"] and not records[0]["success"]
    assert "error" not in records[1] and records[1]["steps"] == 2
    # A crash is not a result: a resumed evaluation runs that episode again, not the other.
    again, *_ = run_jobs(jobs, settings, workers=1, progress=False)
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[2])["key"] == jobs[0].key
    assert again[1] == records[1] and "no_such_camera" in again[0]["error"]


def test_eval_exits_1_when_an_episode_crashed_unless_allowed(tmp_path, capsys):
    """A model that reads 5 state values gets LIBERO's 8: every step raises, every episode
    crashes, and the command says so instead of reporting 0% success."""
    wrong = tmp_path / "wrong_state"
    small_model(views=("agentview",), proprio=True, proprio_dim=5).save_pretrained(wrong)
    argv = ["eval", "libero", str(wrong), "--tasks", "0", "--seeds", "0", "--init-states", "0"]
    argv += ["--size", "32", "--max-steps", "2", "--soft-reset"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err
    assert "crashed: 1 episodes raised" in err and "proprio_dim" in err
    info = json.loads((tmp_path / "a" / "eval_info.json").read_text())
    assert (
        info["overall"]["n_crashed"] == 1 and info["per_group"]["libero_spatial"]["n_crashed"] == 1
    )
    assert main([*argv, "--out", str(tmp_path / "b"), "--allow-crashes"]) == 0


def test_a_proprio_model_gets_the_simulator_state(tmp_path):
    """LIBERO's proprioceptive state reaches a model that reads it: no episode crashes, and the
    state changes the action (the token is read)."""
    from fourdvla.policy import FourDVLAPolicy
    from fourdvla.sim.env import LiberoEnv

    model = small_model(views=("agentview",), proprio=True)  # proprio_dim 8: LIBERO's state
    env = LiberoEnv("libero_spatial", 0, ("agentview",), height=32, width=32, hard_reset=False)
    try:
        job = EvalJob("libero_spatial", 0, 0, 0, (("agentview", "agentview"),))
        record = run_episode(env, FourDVLAPolicy(model), job, max_steps=3)
        assert "error" not in record and record["steps"] == 3
        obs = env.reset(0)
        seen = {"instruction": obs["instruction"], "cameras": obs["cameras"]}
        policy = FourDVLAPolicy(model)
        here = policy.step({**seen, "state": obs["state"]})
        policy.reset()
        moved = policy.step({**seen, "state": obs["state"] + 0.5})
        assert not np.allclose(here, moved)
    finally:
        env.close()


def test_an_evaluation_whose_workers_fail_is_incomplete(checkpoint, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    (broken / "model.safetensors").write_bytes(b"not a weights file")
    out = tmp_path / "eval"
    argv = ["eval", "libero", str(broken), "--out", str(out), "--tasks", "0", "--seeds", "0"]
    argv += ["--init-states", "0-1", "--size", "32", "--max-steps", "2", "--soft-reset"]
    assert main([*argv, "--render", "no-msaa"]) == 1
    assert json.loads((out / "settings.json").read_text())["antialias"] is False
    assert "incomplete: 2 episodes did not run" in capsys.readouterr().err
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert not overall["complete"] and overall["n_missing"] == 2 and overall["n_episodes"] == 0
    assert overall["missing"][0].startswith("libero_spatial/0/0/0/")
    # The checkpoint cannot load: both episodes fail to start, for one reason.
    assert overall["worker_errors"] == [
        "SafetensorError: Error while deserializing header: header too large "
        "(2 episodes did not run)"
    ]
    assert not (out / "episodes.jsonl").read_text()  # nothing stored: a re-run runs them


def test_mvbench_layout(checkpoint, tmp_path):
    info = evaluate_mvbench(
        EvalSettings(checkpoint, tmp_path, height=48, width=48, hard_reset=False, max_steps=2),
        azimuths=[0, 15],
        tasks=[0],
        init_states=[0],
        progress=False,
    )
    assert set(info["per_group"]) == {"mv_000", "mv_015"}
    assert info["overall"]["in_view_pc_success"] == 0.0
    assert info["overall"]["cross_view_pc_success"] == 0.0
    table = (tmp_path / "mvbench_table.txt").read_text()
    assert "In-view" in table and "Cross-view" in table
    assert (tmp_path / "mvbench_polar.png").stat().st_size > 1000
    episode = info["per_episode"][1]
    assert episode["camera_map"] == {"agentview": "mv_015"}


def test_a_checkpoint_missing_files_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"is missing config\.json, model\.safetensors"):
        evaluate_libero(
            EvalSettings(tmp_path, tmp_path / "out"), tasks=[0], init_states=[0], seeds=[0]
        )


def test_chunks_executed_open_loop(tmp_path):
    checkpoint = tmp_path / "chunked"
    small_model(views=("agentview",), chunk=3).save_pretrained(checkpoint)
    common = dict(tasks=[0], init_states=[0], seeds=[0])
    size = dict(height=32, width=32, hard_reset=False)
    with pytest.raises(ValueError, match=r"execute: 4 must be in 1\.\.3"):
        evaluate_libero(EvalSettings(checkpoint, tmp_path / "bad", execute=4, **size), **common)
    settings = EvalSettings(checkpoint, tmp_path / "eval", execute=3, max_steps=5, **size)
    info = evaluate_libero(settings, progress=False, **common)
    assert info["per_episode"][0]["steps"] == 5 and "error" not in info["per_episode"][0]
    assert info["protocol"]["chunk_execution"].startswith("first 3 action(s)")


class EveryFrame(Logged):
    """A logged policy that asks for every frame (as before frames nobody reads were skipped)."""

    def wants_observation(self):
        return True


class Renders:
    """A LIBERO environment that counts the steps it renders."""

    def __init__(self, env):
        self.env, self.rendered = env, 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action, render=True):
        self.rendered += render
        return self.env.step(action, render=render)


def test_a_single_frame_model_renders_only_the_frames_it_predicts_from():
    from fourdvla.policy import FourDVLAPolicy
    from fourdvla.sim.env import LiberoEnv

    model = small_model(views=("agentview",), num_frames=1, chunk=3)
    raw = LiberoEnv("libero_spatial", 0, ("agentview",), height=32, width=32, hard_reset=False)
    job = EvalJob("libero_spatial", 0, 0, 0, (("agentview", "agentview"),))
    try:
        skipping, every = Renders(raw), Renders(raw)
        logged = EveryFrame(FourDVLAPolicy(model, execute=3))
        lean = FourDVLAPolicy(model, execute=3)
        actions = []
        original = lean.act
        lean.act = lambda obs: actions.append(original(obs)) or actions[-1]
        a = run_episode(skipping, lean, job, max_steps=7)
        b = run_episode(every, logged, job, max_steps=7)
        assert a["steps"] == b["steps"] == 7
        np.testing.assert_array_equal(np.stack(actions), np.stack(logged.actions))
        # Predictions at steps 1, 4 and 7 read the frames left by steps 3 and 6 only.
        assert (skipping.rendered, every.rendered) == (2, 7)
        # A history model reads every frame: nothing is skipped.
        assert FourDVLAPolicy(
            small_model(views=("agentview",), chunk=3), execute=3
        ).needs_every_frame
    finally:
        raw.close()
