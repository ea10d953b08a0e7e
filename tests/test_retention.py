"""Checkpoint retention (the recipe's ``keep_last``): once a checkpoint is complete the older
ones beyond the newest keep_last are deleted, the final model stays, and a run resumes from
what is kept as it would from a run that kept everything."""

import json

import numpy as np
import pytest
from helpers import FAST, make_episode

from fourdvla.data.store import EpisodeStore
from fourdvla.train import RECIPES, get_recipe, train
from fourdvla.train.checkpoints import STATE_FILE, prune_checkpoints


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("retention") / "store", create=True)
    for i in range(2):
        store.write(f"ep{i}", make_episode(steps=12, seed=i, views=("agentview",)))
    return store


def recipe(keep: int):
    return get_recipe("demo-cpu").override(
        [*FAST, "max_steps=8", "checkpoint_every=2", f"keep_last={keep}"]
    )


def kept(run) -> list[str]:
    return sorted(p.name for p in (run / "checkpoints").iterdir())


def metrics_lines(run) -> list[str]:
    return (run / "metrics.jsonl").read_text().splitlines()


def losses(run) -> list[float]:
    return [json.loads(line)["loss"] for line in metrics_lines(run)]


def test_only_the_last_checkpoints_remain_and_a_run_resumes_from_them(store, tmp_path):
    everything, two = tmp_path / "everything", tmp_path / "two"
    train(recipe(0), store.root, everything, progress=False)
    assert kept(everything) == ["latest"] + [f"step_000000{n}" for n in (2, 4, 6, 8)]
    train(recipe(2), store.root, two, progress=False)
    assert kept(two) == ["latest", "step_0000006", "step_0000008"]
    assert (two / "model" / "model.safetensors").exists()
    assert (two / "checkpoints" / "latest").read_text() == "step_0000008"
    np.testing.assert_allclose(losses(two), losses(everything), rtol=1e-6)

    # A run killed after step 6's checkpoint: resumed, it ends as the one that kept everything,
    # and deletes what keep_last does not keep.
    (two / "checkpoints" / "latest").write_text("step_0000006")
    (two / "metrics.jsonl").write_text("".join(f"{line}\n" for line in metrics_lines(two)[:6]))
    train(recipe(2), store.root, two, resume=True, progress=False)
    assert kept(two) == ["latest", "step_0000006", "step_0000008"]
    np.testing.assert_allclose(losses(two), losses(everything), rtol=1e-6)

    # keep_last 1: the newest alone, never the one just written.
    one = tmp_path / "one"
    train(recipe(1), store.root, one, progress=False)
    assert kept(one) == ["latest", "step_0000008"]


def test_pruning_keeps_later_and_incomplete_checkpoints(tmp_path):
    root = tmp_path / "checkpoints"
    for step in (1, 2, 3, 5):
        (root / f"step_{step:07d}").mkdir(parents=True)
        (root / f"step_{step:07d}" / STATE_FILE).write_text("{}")
    (root / "step_0000004").mkdir()  # no state file: not a complete checkpoint, left alone
    (root / ".deleted_step_0000000").mkdir()  # what a crash while deleting leaves
    deleted = prune_checkpoints(root, step=3, keep=2)
    assert [p.name for p in deleted] == ["step_0000001"]
    # Step 5 is past the run's step (a resumed run writes it again): kept.
    assert kept(tmp_path) == ["step_0000002", "step_0000003", "step_0000004", "step_0000005"]


def test_the_recipes_retention():
    assert RECIPES["droid-pretrain"].keep_last == 2
    assert RECIPES["libero-finetune"].keep_last == RECIPES["demo-cpu"].keep_last == 0
    with pytest.raises(ValueError, match="keep_last: must be >= 0"):
        get_recipe("demo-cpu").override(["keep_last=-1"])
