"""The proprioceptive token (``FourDVLAConfig.proprio``): the state reaches the prediction when
on and nowhere when off; its running statistics; the dataset, the policy and training feed it."""

import json

import numpy as np
import pytest
import torch
from helpers import make_episode, make_sample, small_model

from fourdvla.data.chaos import FrameChaos
from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA
from fourdvla.model.proprio import ProprioEmbedding
from fourdvla.policy import FourDVLAPolicy
from fourdvla.train import get_recipe, train

FAST = {"num_frames": 1, "current_size": (56, 56), "head_hidden": 64}
STATE_DIM = 3  # the synthetic episodes' state: the gripper's position


def with_state(sample, state):
    sample.state = torch.tensor(state, dtype=torch.float32)
    return sample


def predict(model, samples):
    with torch.no_grad():
        return model(model.processor.collate(samples)).prediction


def test_the_state_changes_the_prediction_only_with_proprio(episode):
    model = small_model(proprio=True, proprio_dim=STATE_DIM, **FAST)
    a = predict(model, [with_state(make_sample(model, episode, 4, []), [0.4, 0.0, 0.3])])
    b = predict(model, [with_state(make_sample(model, episode, 4, []), [0.5, -0.1, 0.2])])
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="reads the state"):
        predict(model, [make_sample(model, episode, 4, [])])

    off = small_model(**FAST)
    assert off.proprio_embedding is None
    plain = predict(off, [make_sample(off, episode, 4, [])])
    given = predict(off, [with_state(make_sample(off, episode, 4, []), [0.4, 0.0, 0.3])])
    assert torch.equal(plain, given)  # a state sent to a model without the token is ignored


def test_running_statistics_are_those_of_all_states_seen_in_training():
    embedding = ProprioEmbedding(4, 16)
    rng = np.random.default_rng(0)
    batches = [rng.normal([0.5, -0.2, 3.0, 0.0], [0.1, 0.3, 2.0, 1e-6], (n, 4)) for n in (1, 5, 9)]
    states = torch.tensor(rng.normal(size=(2, 4)), dtype=torch.float32)
    fresh = embedding.standardise(states)
    torch.testing.assert_close(fresh, states.clamp(-5, 5))  # identity before training
    embedding.train()
    for batch in batches:
        embedding(torch.tensor(batch, dtype=torch.float32))
    seen = np.concatenate(batches)
    assert int(embedding.count) == len(seen)
    np.testing.assert_allclose(embedding.mean.numpy(), seen.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(embedding.var.numpy(), seen.var(0), rtol=1e-4, atol=1e-7)
    # Eval mode reads the statistics without changing them; a constant dimension is divided by
    # MIN_STD, not by ~0, and the result clipped.
    embedding.eval()
    z = embedding.standardise(torch.tensor(seen[:3], dtype=torch.float32))
    embedding(torch.zeros(3, 4))
    assert int(embedding.count) == len(seen)
    expected = (seen[:3] - seen.mean(0)) / np.maximum(seen.std(0), 1e-3)
    np.testing.assert_allclose(z.numpy(), np.clip(expected, -5, 5), rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match=r"expected \(batch, 4\)"):
        embedding(torch.zeros(2, 3))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("proprio") / "store", create=True)
    for i in range(2):
        store.write(f"ep{i}", make_episode(steps=8, seed=i, views=("agentview",)))
    return store


def test_a_sample_carries_the_steps_state(store):
    model = small_model(proprio=True, proprio_dim=STATE_DIM, **FAST)
    dataset = EpisodeDataset(store, model.processor)
    with store.open("ep1") as reader:
        proprio = reader.proprio()
    index = dataset.episode_indices(1)[5]
    assert dataset.locate(index) == ("ep1", 5)
    np.testing.assert_array_equal(dataset[index].state.numpy(), proprio[5])
    assert dataset.collate([dataset[0], dataset[index]]).state.shape == (2, STATE_DIM)

    assert EpisodeDataset(store, small_model(**FAST).processor)[0].state is None
    wrong = small_model(proprio=True, proprio_dim=8, **FAST)
    skipped = EpisodeDataset(store, wrong.processor).skipped
    assert [name for name, _ in skipped] == ["ep0", "ep1"]
    assert "reads a state of 8 values (proprio_dim), the episode has 3 values" in skipped[0][1]
    with pytest.raises(ValueError, match="chaos: not supported"):
        EpisodeDataset(store, model.processor, chaos=FrameChaos(30.0, 0.0, 0))


def test_the_policy_sends_the_observations_state(episode):
    model = small_model(proprio=True, proprio_dim=STATE_DIM, chunk=2, **FAST)
    policy = FourDVLAPolicy(model, execute=2)
    actions = [policy.act(obs) for obs in episode]
    assert all(a.shape == (7,) and np.isfinite(a).all() for a in actions)

    moved = {**episode[0], "state": episode[0]["state"] + 0.2}
    first = FourDVLAPolicy(model).step(episode[0])
    assert not np.allclose(FourDVLAPolicy(model).step(moved), first)
    policy = FourDVLAPolicy(model)
    without = {k: v for k, v in episode[0].items() if k != "state"}
    with pytest.raises(ValueError, match="state: the model reads"):
        policy.step(without)
    with pytest.raises(ValueError, match=r"reads 3 values \(proprio_dim\), got 4"):
        policy.step({**episode[0], "state": np.zeros(4, dtype=np.float32)})
    assert policy.last_offsets == []  # refused before the episode changed
    np.testing.assert_array_equal(policy.step(episode[0]), first)


def test_two_training_steps_feed_the_state_and_the_checkpoint_keeps_its_statistics(store, tmp_path):
    recipe = get_recipe("demo-cpu").override(
        [
            "batch_size=4",
            "num_workers=0",
            "max_steps=2",
            "model.views=agentview",
            "model.num_frames=2",
            "model.head_hidden=64",
            "model.proprio=true",
            f"model.proprio_dim={STATE_DIM}",
        ]
    )
    train(recipe, store.root, tmp_path, progress=False)
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 2
    model = FourDVLA.from_pretrained(tmp_path / "model")
    assert json.loads((tmp_path / "model" / "config.json").read_text())["proprio"] is True
    statistics = model.proprio_embedding
    assert int(statistics.count) == 2 * 4  # two steps of four samples
    with store.open("ep0") as first, store.open("ep1") as second:
        states = np.concatenate([first.proprio(), second.proprio()])
    # The mean of eight of the sixteen states lies within their range.
    assert np.all(statistics.mean.numpy() >= states.min(0) - 1e-6)
    assert np.all(statistics.mean.numpy() <= states.max(0) + 1e-6)
