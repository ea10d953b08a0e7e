"""Two training processes on this CPU (gloo) under the shipped accelerate configurations: FSDP
trains, checkpoints sharded, resumes (after a SIGKILL too) and ends with one process's parameters;
gradient checkpointing changes memory, not numbers.

accelerate 1.16 does not shard on CPU: ``Accelerator(cpu=True)`` runs the processes as DDP
(``MULTI_CPU``) and drops an FSDP plugin without a word (the trainer refuses that, see
``test_fsdp_is_refused_where_accelerate_would_not_shard``). torch's FSDP2 itself runs on CPU over
gloo, so the FSDP runs here lift that one gate in the launched processes (``_shard_on_cpu``):
accelerate's state is marked FSDP with the launch configuration's plugin, as accelerate does on
GPUs. Everything after it is the code a GPU run executes: accelerate's ``fully_shard`` wrapping,
``get_state_dict``, sharded ``save_state`` / ``load_state``, and the trainer.

Each launch runs this file as the training script, so the recipe is built here, not parsed from a
command line: ``python tests/test_distributed_train.py '<json spec>'``.
"""

import dataclasses
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs" / "accelerate"
ACCELERATE = Path(sys.executable).with_name("accelerate")
# The tiny model at small sizes; the vision tower frozen, as in the paper's recipes, so its
# handling under FSDP is exercised; two micro-batches per step (two samples per process each).
FIELDS = {
    "batch_size": 8,
    "grad_accumulation": 2,
    "num_workers": 0,
    "checkpoint_every": 2,
    "log_every": 1,
    "max_steps": 4,
}
MODEL = {"views": ("agentview",), "freeze_vision": True}
# Two processes need two GPUs where there are GPUs (NCCL refuses two ranks on one device).
two_processes = pytest.mark.skipif(
    0 < torch.cuda.device_count() < 2, reason="two processes on one GPU"
)


def recipe(**changes):
    from fourdvla.train import get_recipe

    base = get_recipe("demo-cpu")
    model = {**base.model, **MODEL, **changes.pop("model", {})}
    return dataclasses.replace(base, **{**FIELDS, **changes}, model=model)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from helpers import make_episode

    from fourdvla.data.store import EpisodeStore

    store = EpisodeStore(tmp_path_factory.mktemp("distributed") / "store", create=True)
    for i in range(4):
        store.write(f"ep{i}", make_episode(steps=12, seed=i, views=("agentview",)))
    return store


@pytest.fixture(scope="module")
def one_process(store, tmp_path_factory):
    """The reference: the same recipe in this process, no sharding."""
    from fourdvla.train import train

    out = tmp_path_factory.mktemp("one") / "run"
    train(recipe(), store.root, out, progress=False)
    return out


def launch(config: str, out: Path, data: Path, resume=False, shard=True, changes=None, **popen):
    """``accelerate launch --config_file configs/accelerate/<config>`` of two processes running
    this file's ``__main__`` on ``out``; returns the Popen."""
    spec = {
        "recipe": changes or {},
        "data": str(data),
        "out": str(out),
        "resume": resume,
        "shard_on_cpu": shard,
    }
    command = [
        str(ACCELERATE),
        "launch",
        "--config_file",
        str(CONFIGS / config),
        "--num_processes",
        "2",
        "--main_process_port",
        str(29000 + os.getpid() % 500 + (500 if resume else 0)),
        __file__,
        json.dumps(spec),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "tests")}
    return subprocess.Popen(command, env=env, cwd=REPO, text=True, **popen)


def run(*args, **kwargs) -> str:
    proc = launch(*args, **kwargs, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    output = proc.communicate(timeout=600)[0]
    assert proc.returncode == 0, output[-3000:]
    return output


def weights(out: Path) -> dict[str, torch.Tensor]:
    return load_file(out / "model" / "model.safetensors")


def losses(out: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


def assert_same_weights(got: dict, want: dict, atol: float) -> None:
    assert got.keys() == want.keys()
    for name, tensor in want.items():
        assert got[name].dtype == tensor.dtype, name
        np.testing.assert_allclose(got[name].numpy(), tensor.numpy(), atol=atol, err_msg=name)


def trained_parameters(**changes) -> set[str]:
    from fourdvla.train.trainer import build_model

    model = build_model(recipe(**changes))
    return {name for name, p in model.named_parameters() if p.requires_grad}


@two_processes
def test_fsdp_two_processes_match_one(store, one_process, tmp_path):
    out = tmp_path / "fsdp"
    output = run("fsdp.yaml", out, store.root)
    # Wrapped by layer: each vision and decoder layer is its own unit, the rest the root's.
    assert "FSDP units: FourDVLA x1, InternVLVisionLayer x2, Qwen2DecoderLayer x2" in output
    # Two shards' gradient sums differ from one process's in float rounding only.
    assert_same_weights(weights(out), weights(one_process), atol=1e-5)
    np.testing.assert_allclose(losses(out), losses(one_process), rtol=1e-5)
    # model/ is the from_pretrained folder of an unsharded save, file for file.
    names = sorted(p.name for p in (one_process / "model").iterdir())
    assert sorted(p.name for p in (out / "model").iterdir()) == names
    checkpoint = out / "checkpoints" / "step_0000002"
    assert sorted(p.name for p in (checkpoint / "model").iterdir()) == names
    # accelerate's state is sharded: one file per process for the model and for AdamW.
    for part in ("pytorch_model_fsdp_0", "optimizer_0"):
        shards = sorted(p.name for p in (checkpoint / part).glob("*.distcp"))
        assert shards == ["__0_0.distcp", "__1_0.distcp"]
    # The frozen vision tower has no optimizer state; every trained parameter has.
    from torch.distributed.checkpoint import FileSystemReader

    keys = FileSystemReader(str(checkpoint / "optimizer_0")).read_metadata().state_dict_metadata
    moments = {
        k.removeprefix("optimizer.state.").removesuffix(".exp_avg")
        for k in keys
        if k.endswith(".exp_avg")
    }
    trained = trained_parameters()
    assert moments == trained and not any("vision_tower" in k for k in trained)


@pytest.mark.skipif(torch.cuda.is_available(), reason="accelerate shards on GPUs")
def test_fsdp_is_refused_where_accelerate_would_not_shard(store, tmp_path):
    # Without the lifted gate accelerate would train DDP under an FSDP configuration.
    proc = launch(
        "fsdp.yaml",
        tmp_path / "run",
        store.root,
        shard=False,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    output = proc.communicate(timeout=600)[0]
    assert proc.returncode != 0
    assert "FSDP: the launch configuration asks for FSDP but accelerate runs MULTI_CPU" in output
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_checkpoint_without_accelerates_model_state_resumes(store, one_process, tmp_path):
    # The trainer before accelerate's state held the model kept the weights in model/ only: its
    # checkpoints are today's without accelerate's model.safetensors.
    from fourdvla.train import train

    run = tmp_path / "run"
    shutil.copytree(one_process, run)
    shutil.rmtree(run / "model")
    shutil.rmtree(run / "checkpoints" / "step_0000004")
    (run / "checkpoints" / "step_0000002" / "model.safetensors").unlink()
    (run / "checkpoints" / "latest").write_text("step_0000002")
    lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
    (run / "metrics.jsonl").write_text("".join(lines[:2]))
    train(recipe(), store.root, run, resume=True, progress=False)
    assert_same_weights(weights(run), weights(one_process), atol=1e-6)
    np.testing.assert_allclose(losses(run), losses(one_process), rtol=1e-6)


@pytest.mark.slow
@two_processes
def test_a_killed_fsdp_run_resumes_exactly(store, tmp_path):
    changes = {"max_steps": 10}
    killed = tmp_path / "killed"
    proc = launch(
        "fsdp.yaml",
        killed,
        store.root,
        changes=changes,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    first = killed / "checkpoints" / "step_0000002" / "trainer_state.json"
    deadline = time.time() + 600
    while not first.exists():
        assert proc.poll() is None and time.time() < deadline, "no checkpoint was written"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "model").exists()
    run("fsdp.yaml", killed, store.root, resume=True, changes=changes)
    whole = tmp_path / "whole"
    run("fsdp.yaml", whole, store.root, changes=changes)
    assert len(losses(killed)) == 10
    np.testing.assert_allclose(losses(killed), losses(whole), rtol=1e-6)
    assert_same_weights(weights(killed), weights(whole), atol=1e-6)


@pytest.mark.slow
@two_processes
def test_fsdp_bf16_with_gradient_checkpointing(store, one_process, tmp_path):
    # bf16 compute with float32 gradient reduction, layers recomputed in the backward pass: the
    # losses follow the float32 run's to bf16 rounding, and the saved weights stay float32.
    out = tmp_path / "bf16"
    run("fsdp.yaml", out, store.root, changes={"precision": "bf16", "gradient_checkpointing": True})
    np.testing.assert_allclose(losses(out), losses(one_process), rtol=2e-2)
    assert_same_weights(weights(out), weights(one_process), atol=5e-3)


@pytest.mark.slow
@two_processes
def test_ddp_config_two_processes_match_one(store, one_process, tmp_path):
    out = tmp_path / "ddp"
    run("ddp.yaml", out, store.root, shard=False)
    assert_same_weights(weights(out), weights(one_process), atol=1e-5)
    np.testing.assert_allclose(losses(out), losses(one_process), rtol=1e-5)


def loss_and_gradients(model, batch):
    """One training-mode forward and backward: the loss, each parameter's gradient, and how
    many times the insides of the vision and decoder layers ran (counted at each layer's MLP:
    transformers checkpoints a layer's forward, inside the layer's own hooks)."""
    runs = Counter()
    for module in model.modules():
        kind = type(module).__name__
        if kind in ("InternVLVisionLayer", "Qwen2DecoderLayer"):
            module.mlp.register_forward_pre_hook(lambda _, __, kind=kind: runs.update([kind]))
    model.train()
    loss = model(batch).loss
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    return loss.item(), grads, runs


def test_gradient_checkpointing_gives_the_same_loss_and_gradients(store):
    from fourdvla.data.dataset import EpisodeDataset
    from fourdvla.data.store import EpisodeStore
    from fourdvla.train.trainer import build_model

    # The vision tower trained, so that its layers are checkpointed too.
    plain = build_model(recipe(model={"freeze_vision": False}))
    dataset = EpisodeDataset(EpisodeStore(store.root), plain.processor, augment=False)
    batch = dataset.collate([dataset[i] for i in (0, 5, 17, 30)])
    loss, grads, runs = loss_and_gradients(plain, batch)
    checkpointed = build_model(recipe(gradient_checkpointing=True, model={"freeze_vision": False}))
    loss_c, grads_c, runs_c = loss_and_gradients(checkpointed, batch)
    # Every layer of both towers ran once more when checkpointed: its recompute in the backward.
    assert set(runs) == {"InternVLVisionLayer", "Qwen2DecoderLayer"}
    assert runs_c == Counter({name: 2 * count for name, count in runs.items()})
    np.testing.assert_allclose(loss_c, loss, rtol=1e-6)
    assert grads_c.keys() == grads.keys() == trained_parameters(model={"freeze_vision": False})
    for name, grad in grads.items():
        np.testing.assert_allclose(
            grads_c[name].numpy(), grad.numpy(), rtol=1e-5, atol=1e-8, err_msg=name
        )


# ------------------------------------------------------------------------------ the launched side


def _shard_on_cpu() -> None:
    """Let accelerate run FSDP on CPU processes: where its state would fall back to MULTI_CPU
    (DDP) with an FSDP plugin given, mark it FSDP with that plugin, as it does on GPUs."""
    from accelerate.state import AcceleratorState, PartialState
    from accelerate.utils import DistributedType

    init = AcceleratorState.__init__

    def init_sharded(self, *args, fsdp_plugin=None, **kwargs):
        init(self, *args, fsdp_plugin=fsdp_plugin, **kwargs)
        if fsdp_plugin is not None and self.distributed_type == DistributedType.MULTI_CPU:
            self.distributed_type = DistributedType.FSDP
            PartialState._shared_state["distributed_type"] = DistributedType.FSDP
            self.fsdp_plugin = fsdp_plugin
            if self._mixed_precision != "no":
                fsdp_plugin.set_mixed_precision(self._mixed_precision)

    AcceleratorState.__init__ = init_sharded


if __name__ == "__main__":
    from fourdvla.train import train

    logging.basicConfig(format="%(name)s: %(message)s")
    logging.getLogger("fourdvla.train").setLevel(logging.INFO)  # the FSDP units
    spec = json.loads(sys.argv[1])
    if spec["shard_on_cpu"]:
        _shard_on_cpu()
    train(
        recipe(**spec["recipe"]), spec["data"], spec["out"], resume=spec["resume"], progress=False
    )
