"""Remote evaluation: the simulator here, the model in ``fourdvla serve``; the same actions as
the in-process policy, step for step, and the same eval_info.json."""

import json

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from helpers import Logged, chunked_checkpoint, small_model
from served import Served

from fourdvla.cli import main
from fourdvla.eval.remote import RemotePolicy
from fourdvla.eval.rollout import EvalJob, run_episode
from fourdvla.eval.runner import checkpoint_hash
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sim.env import LiberoEnv


def served_checkpoint(model, checkpoint) -> Served:
    """``fourdvla serve``'s application for ``model``, naming ``checkpoint`` as its own."""
    about = {"checkpoint": str(checkpoint), "checkpoint_sha256": checkpoint_hash(checkpoint)}
    return Served(model, about=about)


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "model"
    return chunked_checkpoint(path), path


def test_in_process_and_through_the_server_act_alike(chunked):
    model, checkpoint = chunked
    env = LiberoEnv("libero_spatial", 0, ("agentview",), height=64, width=64, hard_reset=False)
    job = EvalJob("libero_spatial", 0, 0, 0, (("agentview", "agentview"),))
    try:
        with served_checkpoint(model, checkpoint) as served:
            # Chunks of 3 executed whole: a prediction, two frames observed, a prediction...
            local = Logged(FourDVLAPolicy(model, execute=3))
            remote = Logged(RemotePolicy(served.uri, execute=3))
            here = run_episode(env, local, job, max_steps=6)
            there = run_episode(env, remote, job, max_steps=6)
            remote.policy.close()
        assert here["steps"] == there["steps"] == 6
        np.testing.assert_allclose(np.stack(remote.actions), np.stack(local.actions), atol=1e-5)
    finally:
        env.close()


def test_a_proprio_model_behind_the_server_gets_the_state(tmp_path):
    """The simulator's state travels to the server and is read there as in process."""
    model = small_model(views=("agentview",), proprio=True)
    checkpoint = tmp_path / "proprio"
    model.save_pretrained(checkpoint)
    env = LiberoEnv("libero_spatial", 0, ("agentview",), height=48, width=48, hard_reset=False)
    job = EvalJob("libero_spatial", 0, 0, 0, (("agentview", "agentview"),))
    try:
        with served_checkpoint(model, checkpoint) as served:
            local, remote = Logged(FourDVLAPolicy(model)), Logged(RemotePolicy(served.uri))
            here = run_episode(env, local, job, max_steps=3)
            there = run_episode(env, remote, job, max_steps=3)
            remote.policy.close()
        assert "error" not in here and "error" not in there and there["steps"] == 3
        np.testing.assert_allclose(np.stack(remote.actions), np.stack(local.actions), atol=1e-5)
    finally:
        env.close()


@pytest.mark.slow  # two evaluations, each in a worker process with its simulator: ~50 s
def test_eval_libero_through_a_server_writes_the_same_report(chunked, tmp_path, capsys):
    model, checkpoint = chunked
    common = ["--tasks", "0", "--init-states", "0", "--seeds", "0", "--size", "48"]
    common += ["--max-steps", "3", "--soft-reset", "--workers", "1", "--execute", "3"]
    assert main(["eval", "libero", str(checkpoint), "--out", str(tmp_path / "local"), *common]) == 0
    with served_checkpoint(model, checkpoint) as served:
        argv = ["eval", "libero", "--server", served.uri, "--out", str(tmp_path / "remote")]
        assert main([*argv, *common]) == 0
    local = json.loads((tmp_path / "local" / "eval_info.json").read_text())
    remote = json.loads((tmp_path / "remote" / "eval_info.json").read_text())
    assert remote["protocol"]["server"] == served.uri
    assert remote["protocol"]["checkpoint_sha256"] == local["protocol"]["checkpoint_sha256"]
    for key in ("suites", "tasks", "init_states", "seeds", "max_steps", "chunk_execution"):
        assert remote["protocol"][key] == local["protocol"][key]
    assert set(remote["overall"]) == set(local["overall"])
    keep = ("key", "success", "steps", "camera_map")
    assert [{k: e[k] for k in keep} for e in remote["per_episode"]] == [
        {k: e[k] for k in keep} for e in local["per_episode"]
    ]
    capsys.readouterr()
    assert main(["eval", "libero", str(checkpoint), "--server", served.uri, "--out", "x"]) == 2
    assert "give a checkpoint or --server" in capsys.readouterr().err
