"""The history samplers of the frame sampling ablations: single frame, Grid Pooling, a per-frame
Q-Former and Adaptive Pooling, next to MBS and uniform (``fourdvla.model.history``)."""

import numpy as np
import pytest
import torch
from helpers import make_episode, make_sample, randomise_spatial_embedding, small_model

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA, FourDVLAConfig
from fourdvla.model.history import (
    FrameQFormer,
    GridPooling,
    adaptive_keep,
    compact,
    filled_slots,
)
from fourdvla.model.tokenizer import IMAGE_END, IMAGE_START
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sampling import history_offsets, thumbnail_phi
from fourdvla.train import get_recipe, train

SAMPLERS = ("mbs", "uniform", "single", "grid", "qformer", "adaptive")
# 112 x 112 history frames: a 4 x 4 grid of 16 tokens, so pooling to 2 x 2 compresses.
HISTORY = {"history_size": (112, 112), "window": 6, "num_frames": 3}
# Thresholds at which the random-init tiny model's frames are partly pruned, partly kept (at the
# paper's 0.99 every history frame but the newest is redundant to it).
PARTIAL = {"adaptive_frame_threshold": 0.9999, "adaptive_token_threshold": 0.99}


def model_for(sampler: str, **overrides) -> FourDVLA:
    extra = PARTIAL if sampler == "adaptive" else {}
    model = small_model(sampler=sampler, **{**HISTORY, **extra, **overrides})
    randomise_spatial_embedding(model)
    return model


def llm_lengths(model):
    """The real (unpadded) sequence lengths the language model sees, per call."""
    seen = []
    model.vlm.language_model.register_forward_hook(
        lambda module, args, kwargs, out: seen.append(kwargs["attention_mask"].sum(1).tolist()),
        with_kwargs=True,
    )
    return seen


def predict(model, samples):
    with torch.no_grad():
        return model(model.processor.collate(samples)).prediction


def test_history_token_counts_follow_each_samplers_formula(episode):
    n, k = 6, 4
    phi = np.random.default_rng(0).normal(size=(10, 8))
    for sampler, per_frame, frames in (
        ("mbs", 16, k - 1),
        ("uniform", 16, k - 1),
        ("single", 0, 0),
        ("grid", 4 + 8, k - 1),
        ("qformer", 10, k - 1),
        ("adaptive", 16, n - 1),  # every frame of the window; the model prunes them
    ):
        for temporal, extra in (("concat", 1), ("additive", 0)):
            model = small_model(
                sampler=sampler, window=n, num_frames=k, temporal=temporal, history_size=(112, 112)
            )
            config = model.config
            offsets = history_offsets(config.data_needs(), phi)
            assert len(offsets) - 1 == frames, sampler
            current = config.tokens_per_image(config.current_size) + extra
            history = (per_frame + extra) * frames
            ids = model.processor.prompt_ids("pick", frames)
            assert int((ids == model.processor.image_token_id).sum()) == current + history
    paper = FourDVLAConfig.from_preset("internvl2.5-1b", window=20, num_frames=20)
    assert paper.replace(sampler="grid").tokens_per_history_frame() == 12  # 20 x (4 + 8) in all
    assert paper.replace(sampler="qformer").tokens_per_history_frame() == 10
    assert paper.replace(sampler="mbs").tokens_per_history_frame() == 64

    # What the LLM receives: the prompt plus the action query, the compressed frames included.
    for sampler in ("grid", "qformer"):
        model = model_for(sampler)
        seen = llm_lengths(model)
        sample = make_sample(model, episode, 5, [1, 3])
        predict(model, [sample])
        assert seen == [[len(sample.input_ids) + 1]]


def test_grid_pooling_equals_an_independent_average_pool():
    torch.manual_seed(0)
    pool = GridPooling(dim=6, token_grid=(4, 6), grid=2, queries=8)
    tokens = torch.randn(3, 24, 6)
    out = pool(tokens).detach().numpy()
    assert out.shape == (3, 4 + 8, 6)
    x = tokens.numpy().reshape(3, 4, 6, 6)  # row-major (h, w) grid of the frame's tokens
    content = x.reshape(3, 2, 2, 2, 3, 6).mean(axis=(2, 4)).reshape(3, 4, 6)
    np.testing.assert_allclose(out[:, :4], content, atol=1e-6)
    q = pool.queries.detach().numpy()
    scores = np.einsum("qd,ntd->nqt", q, tokens.numpy()) / np.sqrt(6)
    weights = np.exp(scores - scores.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    attended = np.einsum("nqt,ntd->nqd", weights, tokens.numpy())
    w, b = pool.context.weight.detach().numpy(), pool.context.bias.detach().numpy()
    np.testing.assert_allclose(out[:, 4:], attended @ w.T + b, atol=1e-5)
    with pytest.raises(ValueError, match="token grid"):
        pool(torch.randn(1, 20, 6))

    model = model_for("grid")  # the model's pooling sees the 4 x 4 token grid of 112 x 112
    assert model.history_compressor.token_grid == (4, 4)


def test_the_qformer_reads_each_frame_on_its_own():
    torch.manual_seed(0)
    qformer = FrameQFormer(dim=16, heads=4, queries=10, layers=2)
    frames = torch.randn(2, 9, 16)
    out = qformer(frames)
    assert out.shape == (2, 10, 16)
    changed = frames.clone()
    changed[1, 4] = torch.randn(16)  # (a constant shift would vanish in the LayerNorm)
    again = qformer(changed)
    torch.testing.assert_close(again[0], out[0])  # frame 0's queries never see frame 1
    assert (again[1] - out[1]).abs().max() > 1e-3
    assert model_for("qformer").history_compressor.queries.shape == (10, 64)


@pytest.mark.parametrize("sampler", ["grid", "qformer"])
def test_the_loss_trains_the_compressor(episode, sampler):
    model = model_for(sampler)
    sample = make_sample(model, episode, 5, [1, 3], actions=torch.zeros(1, 7))
    model(model.processor.collate([sample])).loss.backward()
    for name, parameter in model.history_compressor.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_adaptive_pooling_selection_against_a_direct_computation():
    rng = np.random.default_rng(0)
    newest = rng.normal(size=(16, 8))
    changed = newest.copy()
    changed[[3, 7]] = rng.normal(size=(2, 8))  # two positions of the scene changed
    other = rng.normal(size=(16, 8))  # a different scene
    frames = np.stack([newest, newest, changed, 2.0 * changed, other])

    def cos(a, b):
        return (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)

    assert cos(changed.mean(0), newest.mean(0)) < 0.99  # the changed frame is a new frame
    token_cos = cos(changed, newest)
    assert set(np.flatnonzero(token_cos <= 0.96)) == {3, 7}

    keep = adaptive_keep(torch.tensor(frames), 0.99, 0.96, max_frames=5).numpy()
    expected = np.zeros((5, 16), dtype=bool)
    expected[0] = True  # the newest history frame is the first reference, kept whole
    # frame 1 is identical to it: dropped; frame 2 keeps its changed positions only
    expected[2] = token_cos <= 0.96
    # frame 3 is frame 2 scaled (cosine 1): dropped; frame 4, against frame 2:
    expected[4] = cos(other, changed) <= 0.96
    np.testing.assert_array_equal(keep, expected)
    assert expected[4].sum() > 8  # a new scene keeps most of its tokens

    capped = adaptive_keep(torch.tensor(frames), 0.99, 0.96, max_frames=2).numpy()
    np.testing.assert_array_equal(capped[:4], expected[:4])
    assert not capped[4].any()  # the cap (k - 1) keeps the newest distinct frames
    assert not adaptive_keep(torch.tensor(frames), 0.99, 0.96, max_frames=0).any()


def test_filled_slots_and_compaction():
    slots = torch.tensor([[0, 1, 1, 1, 0, 1, 1, 0], [0, 0, 0, 1, 1, 1, 1, 0]], dtype=torch.bool)
    filled = filled_slots(slots, [2, 0, 3])  # three image blocks: 3, 2 and 4 slots long
    expected = [[0, 1, 1, 0, 0, 0, 0, 0], [0, 0, 0, 1, 1, 1, 0, 0]]
    assert filled.int().tolist() == expected
    with pytest.raises(ValueError, match="more tokens"):
        filled_slots(slots, [4, 0, 3])
    with pytest.raises(ValueError, match="image blocks"):
        filled_slots(slots, [1, 1])

    embeds = torch.arange(16, dtype=torch.float32).view(2, 8, 1)
    attention = torch.tensor([[0, 0, 1, 1, 1, 1, 1, 1], [1] * 8])
    keep = torch.tensor([[1, 1, 1, 0, 1, 0, 0, 1], [1, 0, 1, 1, 1, 1, 0, 1]], dtype=torch.bool)
    out, mask = compact(embeds, attention, keep)
    assert mask.tolist() == [[0, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1]]
    assert out[0, 3:, 0].tolist() == [2, 4, 7]  # padding positions do not come back
    assert out[1, :, 0].tolist() == [8, 10, 11, 12, 13, 15]


def test_adaptive_pooling_is_the_prompt_built_without_the_dropped_frames(episode):
    """Every history frame after the newest keeps no token (threshold -1): the model must give
    what a plain model gives for that one frame, with empty image tags for the dropped ones."""
    adaptive = model_for("adaptive", adaptive_token_threshold=-1.0, num_frames=6)
    plain = small_model(**{**HISTORY, "num_frames": 6})
    plain.load_state_dict(adaptive.state_dict())  # no extra parameters: the same weights
    seen = llm_lengths(adaptive)
    t, offsets = 6, [1, 2, 3, 4, 5]
    got = predict(adaptive, [make_sample(adaptive, episode, t, offsets)])

    sample = make_sample(plain, episode, t, [1])
    tokenizer = plain.processor.tokenizer
    start, end = tokenizer.convert_tokens_to_ids([IMAGE_START, IMAGE_END])
    newline = tokenizer("\n", add_special_tokens=False)["input_ids"]
    ids = sample.input_ids.tolist()
    after = len(ids) - ids[::-1].index(end) + len(newline)  # after the last image block
    ids[after:after] = [start, end, *newline] * (len(offsets) - 1)
    sample.input_ids = torch.tensor(ids)
    torch.testing.assert_close(got, predict(plain, [sample]), atol=1e-5, rtol=1e-5)
    assert seen == [[len(ids) + 1]]


def test_adaptive_batches_of_different_lengths_equal_single_samples(episode):
    model = model_for("adaptive", num_frames=6)
    seen = llm_lengths(model)
    samples = [make_sample(model, episode, 9, [1, 2, 3, 4, 5]), make_sample(model, episode, 3, [1])]
    alone = torch.cat([predict(model, [s]) for s in samples])
    lengths = seen[:]
    torch.testing.assert_close(predict(model, samples), alone, atol=1e-5, rtol=1e-5)
    full = [len(s.input_ids) + 1 for s in samples]
    assert lengths[0][0] < full[0]  # tokens were pruned
    assert seen[-1] == [lengths[0][0], lengths[1][0]]


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_the_policy_runs_every_sampler_cached_as_uncached(episode, sampler):
    model = model_for(sampler)
    cached, uncached = FourDVLAPolicy(model), FourDVLAPolicy(model, cache_history=False)
    needs = model.config.data_needs()
    for t, obs in enumerate(episode[:6]):
        a, b = cached.step(obs), uncached.step(obs)
        np.testing.assert_allclose(a, b, atol=1e-5)
        assert cached.last_offsets == uncached.last_offsets
        # Independently: the sampler on the raw frames' thumbnails, the model on raw frames.
        n = min(t + 1, needs.window)
        phis = np.stack(
            [thumbnail_phi(episode[t - j]["cameras"]["agentview"]["rgb"]) for j in range(n)]
        )
        assert cached.last_offsets == history_offsets(needs, phis)
        expected = predict(model, [make_sample(model, episode, t, cached.last_offsets[1:])])[0, 0]
        np.testing.assert_allclose(a[:6], expected[:6].numpy(), atol=1e-5)
    if sampler == "single":
        assert cached.last_offsets == [0] and len(cached._frames) == 1
        assert all(f.history is None for f in cached._frames)  # nothing cached or encoded

    chunked = model_for(sampler, chunk=2)
    policy = FourDVLAPolicy(chunked, execute=2)
    actions = [policy.act(obs) for obs in episode[:4]]
    assert all(a.shape == (7,) and np.isfinite(a).all() for a in actions)


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_save_and_load_every_sampler(tmp_path, episode, sampler):
    model = model_for(sampler)
    model.save_pretrained(tmp_path / "ckpt")
    loaded = FourDVLA.from_pretrained(tmp_path / "ckpt")
    saved, original = loaded.config.to_dict(), model.config.to_dict()
    assert {k: v for k, v in saved.items() if k != "internvl"} == {
        k: v for k, v in original.items() if k != "internvl"
    }
    if sampler in ("grid", "qformer"):
        assert any(k.startswith("history_compressor.") for k in loaded.state_dict())
    offsets = [] if sampler == "single" else [1, 3]
    samples = [make_sample(model, episode, 6, offsets), make_sample(model, episode, 2, offsets[:1])]
    assert torch.equal(predict(model, samples), predict(loaded, samples))


def test_a_config_without_the_new_fields_loads_as_before(tmp_path):
    config = small_model().config.to_dict()
    for name in (
        "grid_size",
        "grid_queries",
        "qformer_queries",
        "qformer_layers",
        "adaptive_frame_threshold",
        "adaptive_token_threshold",
    ):
        del config[name]
    loaded = FourDVLAConfig.from_dict(config)
    assert loaded.sampler == "mbs" and loaded.tokens_per_history_frame() == 4
    assert small_model().history_compressor is None


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"sampler": "pooling"}, "sampler"),
        ({"sampler": "grid", "grid_size": 0}, "grid_size"),
        ({"qformer_queries": 0}, "qformer_queries"),
        ({"grid_queries": -1}, "grid_queries"),
        ({"adaptive_frame_threshold": 1.5}, "adaptive_frame_threshold"),
    ],
)
def test_bad_history_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        FourDVLAConfig.from_preset("tiny", **overrides)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("samplers") / "store", create=True)
    for i in range(2):
        store.write(f"ep{i}", make_episode(steps=8, seed=i, views=("agentview",)))
    return store


def test_single_frame_samples_carry_no_history(store):
    model = small_model(sampler="single", window=6, num_frames=3)
    assert (model.config.data_needs().window, model.config.data_needs().num_frames) == (1, 1)
    dataset = EpisodeDataset(store, model.processor)
    assert all(not dataset[i].history for i in range(len(dataset)))


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_two_training_steps_with_each_sampler(store, tmp_path, sampler):
    recipe = get_recipe("demo-cpu").override(
        [
            f"model.sampler={sampler}",
            "model.views=agentview",
            "model.window=4",
            "batch_size=4",
            "num_workers=0",
            "max_steps=2",
            "log_every=1",
            "checkpoint_every=2",
        ]
    )
    summary = train(recipe, store.root, tmp_path / "run", progress=False)
    assert summary["steps"] == 2
    loaded = FourDVLA.from_pretrained(tmp_path / "run" / "model")
    assert loaded.config.sampler == sampler
