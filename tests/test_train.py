import importlib.util
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from helpers import FAST, cli, make_episode
from safetensors.torch import load_file, save_file

from fourdvla.data.store import EpisodeStore
from fourdvla.train import RECIPES, get_recipe, train
from fourdvla.train.trainer import build_model


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("train") / "store", create=True)
    for i in range(4):
        store.write(f"ep{i}", make_episode(steps=12, seed=i, views=("agentview",)))
    return store


def weights(run):
    return load_file(run / "model" / "model.safetensors")


def losses(run):
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_the_papers_recipes():
    droid, libero = RECIPES["droid-pretrain"], RECIPES["libero-finetune"]
    assert (droid.learning_rate, droid.batch_size, droid.epochs) == (2e-5, 512, 1.0)
    assert droid.normalization == "droid_scale" and droid.model["lambda_d"] == 1.0
    assert droid.model["current_size"] == (252, 448) and droid.preset == "internvl2.5-4b"
    assert (droid.model["window"], droid.model["num_frames"]) == (20, 6)
    assert (libero.learning_rate, libero.batch_size, libero.epochs) == (4e-5, 128, 20.0)
    assert libero.model["lambda_d"] == 0.0 and libero.normalization == "bounds_q99"
    assert (libero.model["window"], libero.model["num_frames"]) == (20, 5)
    assert libero.model["current_size"] == (448, 448)
    assert libero.model["history_size"] == (224, 224)
    for recipe in RECIPES.values():
        recipe.model_config()  # every recipe builds a valid model config


def test_overrides():
    recipe = get_recipe("demo-cpu").override(
        [
            "max_steps=7",
            "augment=false",
            "model.views=agentview,robot0_eye_in_hand",
            "model.current_size=224,224",
            "learning_rate=3e-4",
            "model.spatial=no",
        ]
    )
    assert recipe.max_steps == 7 and recipe.augment is False and recipe.learning_rate == 3e-4
    assert recipe.model["views"] == ("agentview", "robot0_eye_in_hand")
    assert recipe.model["current_size"] == (224, 224) and recipe.model["spatial"] is False
    with pytest.raises(ValueError, match="Unrecognized options: --max_step=3"):
        recipe.override(["max_step=3"])
    with pytest.raises(ValueError, match=r"Unrecognized options: --model\.spacial=true"):
        recipe.override(["model.spacial=true"])
    with pytest.raises(ValueError, match="not key=value"):
        recipe.override(["max_steps"])
    for bad, field in (
        ("checkpoint_every=0", "checkpoint_every"),
        ("log_every=0", "log_every"),
        ("max_steps=-3", "max_steps"),
        ("warmup_ratio=2", "warmup_ratio"),
        ("learning_rate=-1", "learning_rate"),
        ("num_workers=-2", "num_workers"),
    ):
        with pytest.raises(ValueError, match=field):
            recipe.override([bad])
    with pytest.raises(ValueError, match="epochs"):
        recipe.override(["epochs=-1", "max_steps=0"])
    with pytest.raises(ValueError, match="recipe: unknown 'demo'"):
        get_recipe("demo")


def test_two_processes_match_one(store, tmp_path):
    common = [
        "train",
        "--recipe",
        "demo-cpu",
        "--data",
        str(store.root),
        *(f"--{assignment}" for assignment in FAST),
        "--max_steps=3",
    ]
    subprocess.run(cli(*common, "--out", str(tmp_path / "one")), check=True, capture_output=True)
    result = subprocess.run(
        cli(*common, "--out", str(tmp_path / "two"), torchrun=True),
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    one, two = weights(tmp_path / "one"), weights(tmp_path / "two")
    for name, tensor in one.items():
        np.testing.assert_allclose(two[name].numpy(), tensor.numpy(), atol=1e-4, err_msg=name)
    np.testing.assert_allclose(losses(tmp_path / "two"), losses(tmp_path / "one"), rtol=1e-5)


def test_a_killed_run_resumes_exactly(store, tmp_path):
    common = [
        "train",
        "--recipe",
        "demo-cpu",
        "--data",
        str(store.root),
        *(f"--{assignment}" for assignment in FAST),
        "--max_steps=30",
    ]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        cli(*common, "--out", str(killed)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    # ``latest`` is written after the checkpoint folder is renamed into place: kill after it.
    latest_file = killed / "checkpoints" / "latest"
    deadline = time.time() + 300
    while not latest_file.exists():
        assert proc.poll() is None and time.time() < deadline, "no checkpoint was written"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    latest = latest_file.read_text()
    assert not (killed / "model").exists() and latest.startswith("step_")
    subprocess.run(cli(*common, "--out", str(killed), "--resume"), check=True, capture_output=True)
    whole = tmp_path / "whole"
    subprocess.run(cli(*common, "--out", str(whole)), check=True, capture_output=True)
    np.testing.assert_allclose(losses(killed), losses(whole), rtol=1e-6)
    assert len(losses(killed)) == 30
    for name, tensor in weights(whole).items():
        np.testing.assert_allclose(
            weights(killed)[name].numpy(), tensor.numpy(), atol=1e-6, err_msg=name
        )
    # Every checkpoint is a from_pretrained folder carrying the action statistics.
    assert (whole / "checkpoints" / "step_0000030" / "model" / "action_stats.json").exists()


def test_bad_inputs_fail_before_any_work(store, tmp_path):
    recipe = get_recipe("demo-cpu").override([*FAST, "max_steps=2"])
    wrist = recipe.override(["model.views=robot0_eye_in_hand"])
    with pytest.raises(ValueError, match=r"no usable episode for views \['robot0_eye_in_hand'\]"):
        train(wrist, store.root, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "checkpoints").exists()
    with pytest.raises(ValueError, match=r"resume: .* has no complete checkpoint"):
        train(recipe, store.root, tmp_path / "nothing", resume=True, progress=False)
    with pytest.raises(ValueError, match=r"init_from: .* has no config\.json"):
        train(
            recipe.override([f"init_from={tmp_path}"]), store.root, tmp_path / "x", progress=False
        )
    with pytest.raises(ValueError, match="not an episode store"):
        train(recipe, tmp_path, tmp_path / "y", progress=False)
    if importlib.util.find_spec("wandb") is None:  # accelerate would drop the tracker silently
        with pytest.raises(ValueError, match="wandb: the wandb package is not installed"):
            train(recipe, store.root, tmp_path / "w", wandb=True, progress=False)


def test_an_epoch_ends_with_its_partial_accumulation(store, tmp_path):
    # 48 samples in micro-batches of 2 are 24 batches; with 5 per step accelerate steps 5 times
    # an epoch (the last on 4 batches), so one epoch is 5 steps, not 24 // 5 = 4.
    recipe = get_recipe("demo-cpu").override(
        [*FAST, "batch_size=10", "grad_accumulation=5", "epochs=1", "max_steps=0"]
    )
    train(recipe, store.root, tmp_path / "run", progress=False)
    steps = [
        json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    ]
    assert [s["step"] for s in steps] == [1, 2, 3, 4, 5]
    assert {s["epoch"] for s in steps} == {0}


def test_fine_tuning_a_checkpoint_takes_the_recipes_model_fields(store, tmp_path, caplog):
    # Pretrain on one camera name with one set of sizes and k, then fine-tune on another.
    exterior = EpisodeStore(tmp_path / "exterior", create=True)
    for i in range(2):
        episode = make_episode(steps=12, seed=i, views=("agentview",))
        episode.cameras = {"exterior_1": episode.cameras.pop("agentview")}
        exterior.write(f"ep{i}", episode)
    pretrain = get_recipe("demo-cpu").override(
        [
            *FAST,
            "max_steps=2",
            "model.views=exterior_1",
            "model.current_size=56,84",
            "model.num_frames=6",
            "model.lambda_d=1.0",
        ]
    )
    train(pretrain, exterior.root, tmp_path / "pretrain", progress=False)
    pretrained = weights(tmp_path / "pretrain")

    finetune = get_recipe("demo-cpu").override(
        [
            *FAST,
            "max_steps=2",
            f"init_from={tmp_path / 'pretrain' / 'model'}",
            "model.views=agentview",
            "model.lambda_d=0.0",
            "model.num_frames=3",
            "model.chunk=4",
            "model.crop_area=0.9",
        ]
    )
    with caplog.at_level("WARNING", logger="fourdvla.model.modeling"):
        model = build_model(finetune)
    config = model.config
    assert config.views == ("agentview",) and config.current_size == (112, 112)
    assert (config.num_frames, config.lambda_d, config.chunk, config.crop_area) == (3, 0.0, 4, 0.9)
    assert model.processor.config == config
    state = model.state_dict()
    # The backbone, spatial and temporal weights are the checkpoint's; only the resized head
    # layer starts afresh, and the log names it.
    for name, tensor in pretrained.items():
        if name.startswith("action_head.2."):
            assert state[name].shape[0] == 4 * 7 != tensor.shape[0]
        else:
            np.testing.assert_array_equal(state[name].numpy(), tensor.numpy(), err_msg=name)
    assert "action_head.2.weight" in caplog.text and "vlm." not in caplog.text

    train(finetune, store.root, tmp_path / "finetune", progress=False)
    saved = json.loads((tmp_path / "finetune" / "model" / "config.json").read_text())
    assert saved["views"] == ["agentview"] and saved["chunk"] == 4 and saved["num_frames"] == 3


def test_a_checkpoint_that_lost_backbone_weights_is_refused(store, tmp_path):
    run = tmp_path / "run"
    train(get_recipe("demo-cpu").override([*FAST, "max_steps=1"]), store.root, run, progress=False)
    state = weights(run)
    del state["vlm.multi_modal_projector.linear_1.weight"]
    save_file(state, run / "model" / "model.safetensors")
    with pytest.raises(ValueError, match="weights do not match the config"):
        build_model(
            get_recipe("demo-cpu").override([f"init_from={run / 'model'}", "model.chunk=2"])
        )


def test_a_recipe_trains_on_a_view_pool_under_chaos(tmp_path):
    store = EpisodeStore(tmp_path / "views", create=True)
    for i in range(2):
        episode = make_episode(steps=12, seed=i, views=("agentview", "wrist"))
        episode.metadata["action_rotation"] = "rotvec"
        store.write(f"ep{i}", episode)
    recipe = get_recipe("demo-cpu").override(
        [
            *FAST,
            "max_steps=2",
            "model.views=rig",
            "view_pool=agentview,wrist",
            "chaos_rotation_deg=90",
            "chaos_translation_m=0.5",
        ]
    )
    assert recipe.chaos().rotation_deg == 90 and recipe.chaos().seed == recipe.seed
    summary = train(recipe, store.root, tmp_path / "run", progress=False)
    assert summary["samples"] == 2 * 2 * 12  # two sources per episode
    stats = json.loads((tmp_path / "run" / "model" / "action_stats.json").read_text())
    raw = np.concatenate([store.open(n).actions for n in ("ep0", "ep1")])
    assert not np.allclose(stats["stats"]["q01"][:3], np.quantile(raw, 0.01, axis=0)[:3])
    with pytest.raises(ValueError, match="chaos_rotation_deg"):
        recipe.override(["chaos_rotation_deg=200"])


def test_the_model_card_states_the_datas_action_conventions(tmp_path):
    """action_rotation and action_units come from the episodes' metadata where every episode
    records the same; a disagreement leaves the fact unrecorded rather than guessed."""
    store = EpisodeStore(tmp_path / "store", create=True)
    for i, units in enumerate(["LIBERO OSC_POSE controller units", "metres"]):
        episode = make_episode(steps=12, seed=i, views=("agentview",))
        episode.metadata.update(action_rotation="rotvec", action_units=units)
        store.write(f"ep{i}", episode)
    recipe = get_recipe("demo-cpu").override([*FAST, "max_steps=3"])
    train(recipe, store.root, tmp_path / "run", progress=False)
    run = tmp_path / "run"
    for card in (
        run / "model" / "README.md",
        run / "checkpoints" / "step_0000003" / "model" / "README.md",
    ):
        text = card.read_text()
        assert "`rotvec`" in text
        assert "not recorded in this checkpoint: the training data's `action_units`" in text
