"""The batched evaluation path (``fourdvla.eval.batched``): one model in the evaluating process
answers the simulator workers' steps. On the CPU it acts as the per-worker path does, step for
step, and writes the same episodes; eval_info.json says which path, device and dtype ran."""

import json
from dataclasses import replace
from multiprocessing import AuthenticationError
from multiprocessing.connection import Client

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from helpers import Logged, chunked_checkpoint

from fourdvla.eval import EvalSettings, evaluate_libero
from fourdvla.eval.batched import ModelHost, hosted_policy
from fourdvla.eval.rollout import EvalJob, run_episode
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sim.env import LiberoEnv


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "model"
    return chunked_checkpoint(path), path


def test_a_hosted_policy_acts_as_the_policy_in_process(chunked):
    model, _ = chunked
    env = LiberoEnv("libero_spatial", 0, ("agentview",), height=64, width=64, hard_reset=False)
    job = EvalJob("libero_spatial", 0, 0, 0, (("agentview", "agentview"),))
    try:
        with ModelHost(model) as host:
            local = Logged(FourDVLAPolicy(model, execute=3))
            hosted = Logged(hosted_policy(host.address, execute=3))
            here = run_episode(env, local, job, max_steps=7)
            there = run_episode(env, hosted, job, max_steps=7)
            hosted.policy.close()
            stats = host.stats.to_dict()
        assert here["steps"] == there["steps"] == 7
        np.testing.assert_allclose(np.stack(hosted.actions), np.stack(local.actions), atol=1e-5)
        assert stats["steps"] == 3 and stats["largest_batch"] == 1  # predictions at 0, 3, 6
    finally:
        env.close()


def test_strangers_are_refused_and_a_bad_observation_fails_its_own_step_only(chunked):
    model, _ = chunked
    with ModelHost(model) as host:
        with pytest.raises(AuthenticationError):  # the socket is local, but not open to all
            Client(host.address.address, family="AF_UNIX", authkey=b"guessed")
        policy = hosted_policy(host.address)
        with pytest.raises(ValueError, match="instruction"):
            policy.act({"cameras": {}})
        policy.reset()  # the session goes on
        policy.close()


def test_batched_on_the_cpu_reports_its_path_and_resumes_only_in_its_dtype(chunked, tmp_path):
    _, checkpoint = chunked
    settings = EvalSettings(
        checkpoint, tmp_path, batched=True, height=48, width=48, hard_reset=False, max_steps=3
    )
    common = dict(tasks=[0], init_states=[0, 1], seeds=[0], progress=False)
    info = evaluate_libero(replace(settings, execute=3), workers=2, **common)
    assert info["overall"]["complete"] and info["overall"]["n_crashed"] == 0
    assert all(e["steps"] == 3 for e in info["per_episode"])
    protocol = info["protocol"]
    assert protocol["inference"] == "batched"
    assert protocol["device"] == "cpu" and protocol["model_dtype"] == "float32"
    host = protocol["model_host"]
    assert host["steps"] == 2 and 1 <= host["largest_batch"] <= 2  # one prediction an episode

    # The dtype is part of what the episodes depend on: resuming in another is refused.
    with pytest.raises(ValueError, match=r"dtype 'float32' \(now 'bfloat16'\)"):
        evaluate_libero(replace(settings, execute=3, dtype="bfloat16"), **common)
    # An evaluation stored before device and dtype were settings ran on the CPU in the
    # checkpoint's dtype: it resumes (all done here, so no model is loaded).
    stored = tmp_path / "settings.json"
    fingerprint = json.loads(stored.read_text())
    assert fingerprint["device"] == "cpu" and fingerprint["dtype"] == "float32"
    old = {k: v for k, v in fingerprint.items() if k not in ("device", "dtype")}
    stored.write_text(json.dumps(old))
    again = evaluate_libero(replace(settings, execute=3, batched=False), **common)
    assert again["overall"]["n_episodes"] == 2 and again["protocol"]["inference"] == "per-worker"
    assert "model_host" not in again["protocol"]


@pytest.mark.slow  # three evaluations, each with its worker processes and simulators
def test_batched_and_per_worker_write_the_same_episodes(chunked, tmp_path):
    _, checkpoint = chunked
    size = dict(height=48, width=48, hard_reset=False, max_steps=8, execute=3)
    common = dict(tasks=[0], init_states=[0, 1, 2], seeds=[0], progress=False)
    batched = evaluate_libero(
        EvalSettings(checkpoint, tmp_path / "batched", batched=True, **size), workers=3, **common
    )
    per_worker = evaluate_libero(
        EvalSettings(checkpoint, tmp_path / "per_worker", **size), workers=1, **common
    )
    keep = ("key", "success", "steps", "camera_map", "sum_reward")
    assert [{k: e[k] for k in keep} for e in batched["per_episode"]] == [
        {k: e[k] for k in keep} for e in per_worker["per_episode"]
    ]
    assert batched["protocol"]["model_host"]["steps"] == 3 * 3  # predictions at 0, 3, 6


def test_eval_settings_check_device_dtype_and_path(tmp_path):
    assert EvalSettings("ckpt", tmp_path, device="cuda").inference == "batched"
    assert EvalSettings("ckpt", tmp_path, device="cuda:1", batched=False).inference == "per-worker"
    assert EvalSettings("", tmp_path, server="ws://host:8000").inference == "server"
    with pytest.raises(ValueError, match="dtype: unknown 'fp8'"):
        EvalSettings("ckpt", tmp_path, dtype="fp8")
    with pytest.raises(ValueError, match="device: 'gpu' is not a torch device"):
        EvalSettings("ckpt", tmp_path, device="gpu")
    with pytest.raises(ValueError, match="server: the model runs in the server"):
        EvalSettings("", tmp_path, server="ws://host:8000", device="cuda")
