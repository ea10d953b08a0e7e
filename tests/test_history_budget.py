"""The history budget options: history features derived from the current encode
(``history_from_current``) and pooled history tokens (``history_pool``)."""

import numpy as np
import pytest
import torch
from helpers import make_episode, randomise_spatial_embedding, small_model

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA, FourDVLAConfig, Sample
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sampling import history_offsets, thumbnail_phi

# Current frames at 224 (a 16 x 16 patch grid), history at 112 (8 x 8 patches, 4 x 4 tokens), so
# deriving pools 2 x 2 patches and history_pool=2 leaves 2 x 2 tokens a frame.
BUDGET = {"current_size": (224, 224), "history_size": (112, 112), "window": 6, "num_frames": 3}
OPTIONS = {
    "derived": {"history_from_current": True},
    "pooled": {"history_pool": 2},
    "derived+pooled": {"history_from_current": True, "history_pool": 2},
}
VIEWS = ("agentview", "wrist")
CURRENT_SLOTS = 64 + 1  # a current view at 224: 8 x 8 tokens and its temporal token


def budget_model(**overrides) -> FourDVLA:
    model = small_model(**{**BUDGET, **overrides})
    randomise_spatial_embedding(model)
    return model.eval()


def count_encoded(model) -> list[tuple[int, ...]]:
    """The (N, 3, H, W) shape of every batch through the vision tower."""
    shapes = []
    model.vlm.vision_tower.register_forward_hook(
        lambda module, args, kwargs, out: shapes.append(tuple(kwargs["pixel_values"].shape)),
        with_kwargs=True,
    )
    return shapes


def llm_inputs(model) -> list[torch.Tensor]:
    """The embeddings the language model reads, per call."""
    seen = []
    model.vlm.language_model.register_forward_pre_hook(
        lambda module, args, kwargs: seen.append(kwargs["inputs_embeds"].detach().clone()),
        with_kwargs=True,
    )
    return seen


def sample_for(model, episode, t: int, offsets: list[int]) -> Sample:
    """Frame t with history frames t - j, built as the training data builds them
    (``processor.history_view``, pixels, nothing cached)."""
    proc, cfg = model.processor, model.config
    cameras = episode[t]["cameras"]
    return Sample(
        input_ids=proc.prompt_ids(episode[t]["instruction"], len(offsets)),
        current=[proc.view(cameras[v], cfg.current_size) for v in cfg.views],
        history=[proc.history_view(episode[t - j]["cameras"][cfg.views[0]]) for j in offsets],
        history_offsets=list(offsets),
        timestep=t,
    )


def forward(model, samples):
    with torch.no_grad():
        return model(model.processor.collate(samples))


def block_means(x: np.ndarray, grid: tuple[int, int], factor: int) -> np.ndarray:
    """(N, h * w, D) row-major grid -> (N, h / f * w / f, D), the mean of each f x f block."""
    n, _, d = x.shape
    h, w = grid
    blocks = x.reshape(n, h // factor, factor, w // factor, factor, d)
    return blocks.mean(axis=(2, 4)).reshape(n, -1, d)


def test_token_counts_of_each_option(episode):
    paper = FourDVLAConfig.from_preset("internvl2.5-1b")  # 448 now, 224 as history
    assert (paper.history_from_current, paper.history_pool) == (False, 1)
    assert paper.history_token_grid == (8, 8) and paper.history_downscale == 2
    for overrides, per_frame in (
        ({}, 64),
        ({"history_from_current": True}, 64),
        ({"history_pool": 2}, 16),
        ({"history_pool": 4}, 4),
        ({"history_from_current": True, "history_pool": 2}, 16),
        ({"sampler": "uniform", "history_pool": 2}, 16),
        ({"sampler": "adaptive", "history_pool": 2}, 16),
    ):
        assert paper.replace(**overrides).tokens_per_history_frame() == per_frame, overrides

    for name, overrides in OPTIONS.items():
        model = budget_model(**overrides)
        per_frame = 16 // model.config.history_pool**2
        ids = model.processor.prompt_ids("pick", 2)
        slots = int((ids == model.processor.image_token_id).sum())
        assert slots == (64 + 1) + 2 * (per_frame + 1), name  # a temporal token each
        seen = llm_inputs(model)
        sample = sample_for(model, episode, 5, [1, 3])
        assert sample.history[0].pixels.shape[-1] == (224 if "derived" in name else 112)
        assert sample.history[0].points.shape == (8, 8, 3)  # the history grid, always
        forward(model, [sample])
        assert seen[0].shape[1] == len(sample.input_ids) + 1  # the prompt, then the query


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"sampler": "single", "history_from_current": True}, "single sampler"),
        ({"sampler": "single", "history_pool": 2}, "single sampler"),
        ({"sampler": "grid", "history_pool": 2}, "compresses each history frame itself"),
        ({"sampler": "qformer", "history_pool": 2}, "compresses each history frame itself"),
        ({"history_pool": 0}, "history_pool: must be >= 1"),
        ({"history_pool": 3}, "does not divide the 8x8 token grid"),
        ({"history_from_current": True, "history_size": (168, 168)}, "same whole multiple"),
        ({"history_from_current": True, "history_size": (224, 112)}, "same whole multiple"),
        ({"history_from_current": True, "current_size": (224, 224)}, None),  # the same size
        ({"history_from_current": True, "history_size": (672, 672)}, "same whole multiple"),
    ],
)
def test_options_that_make_no_sense_are_refused(overrides, message):
    if message is None:
        assert FourDVLAConfig.from_preset("internvl2.5-1b", **overrides).history_downscale == 1
        return
    with pytest.raises(ValueError, match=message):
        FourDVLAConfig.from_preset("internvl2.5-1b", **overrides)


def test_derived_history_features_are_the_pooled_current_encode(episode):
    model = budget_model(history_from_current=True)
    proc, cfg = model.processor, model.config
    camera = episode[4]["cameras"]["agentview"]
    current = proc.view(camera, cfg.current_size)
    history = proc.history_view(camera)
    assert torch.equal(history.pixels, current.pixels)  # the frame's current-size image
    with torch.no_grad():
        encoded = model.encode_images(current.pixels[None]).numpy()  # (1, 16 * 16, D)
        expected = block_means(encoded, (16, 16), 2)
        np.testing.assert_allclose(
            model.encode_history(history.pixels[None]).numpy(), expected, atol=1e-6
        )
        with pytest.raises(ValueError, match="history_from_current encodes history frames"):
            model.encode_history(proc.view(camera, cfg.history_size).pixels[None])

    # The forward pass returns the same for its primary view; the policy caches it, with no
    # vision-tower pass beyond the current view's.
    output = forward(model, [sample_for(model, episode, 4, [1])])
    np.testing.assert_allclose(output.history_features.numpy(), expected, atol=1e-6)
    assert forward(budget_model(), [sample_for(model, episode, 4, [])]).history_features is None
    policy = FourDVLAPolicy(model)
    shapes = count_encoded(model)
    for obs in episode[:5]:
        policy.step(obs)
    assert shapes == [(1, 3, 224, 224)] * 5
    cached = policy._frames[0].history
    assert cached.pixels is None and cached.features.shape == (64, 64)
    np.testing.assert_allclose(cached.features[None].numpy(), expected, atol=1e-5)


def test_a_derived_history_frame_differs_from_the_papers_in_its_pixels_only(episode):
    model = budget_model(history_from_current=True)
    proc, cfg = model.processor, model.config
    camera = episode[7]["cameras"]["agentview"]
    paper = budget_model().processor.history_view(camera)
    assert paper.pixels.shape == (3, 112, 112)
    current, shared = proc.frame_views(camera)
    for view in (proc.history_view(camera), shared):
        assert torch.equal(view.points, paper.points)
        assert torch.equal(view.point_mask, paper.point_mask)
        assert torch.equal(view.pixels, proc.view(camera, cfg.current_size).pixels)
    assert shared.pixels is current.pixels  # one image for both, not a second resize
    assert torch.equal(current.points, proc.view(camera, cfg.current_size).points)


def test_pooled_tokens_are_block_means_and_each_keeps_its_own_3d_cue(episode):
    model = budget_model(history_pool=2)
    sample = sample_for(model, episode, 5, [2])
    seen = llm_inputs(model)
    forward(model, [sample])
    slots = (sample.input_ids == model.processor.image_token_id).nonzero()[:, 0]
    first = CURRENT_SLOTS + 1  # after the current block and the history frame's T token
    pooled = seen[0][0, slots[first:]].numpy()
    assert pooled.shape == (4, 64)
    view = sample.history[0]
    with torch.no_grad():
        tokens = model.spatial_tokens(
            model.encode_images(view.pixels[None]), view.points[None], view.point_mask[None]
        )
    np.testing.assert_allclose(pooled, block_means(tokens.numpy(), (4, 4), 2)[0], atol=1e-5)

    # Move the points of the top-left pooled token's 4 x 4 patches only: that token changes,
    # the other three do not.
    view.points[:4, :4] += 0.2
    view.point_mask[:4, :4] = True
    forward(model, [sample])
    moved = seen[1][0, slots[first:]].numpy()
    assert np.abs(moved[0] - pooled[0]).max() > 1e-3
    np.testing.assert_allclose(moved[1:], pooled[1:], atol=1e-6)


@pytest.mark.parametrize("sampler", ["mbs", "uniform"])
@pytest.mark.parametrize("option", list(OPTIONS))
def test_cached_policy_steps_equal_the_training_forward(episode, option, sampler):
    model = budget_model(sampler=sampler, views=VIEWS, **OPTIONS[option])
    shapes = count_encoded(model)
    cached, uncached = FourDVLAPolicy(model), FourDVLAPolicy(model, cache_history=False)
    needs = model.config.data_needs()
    for t, obs in enumerate(episode[:5]):
        before = len(shapes)
        a = cached.step(obs)
        history_encodes = shapes[before + 1 :]  # after the current views' pass
        assert history_encodes == ([] if "derived" in option else [(1, 3, 112, 112)])
        b = uncached.step(obs)
        np.testing.assert_allclose(a, b, atol=1e-5)
        n = min(t + 1, needs.window)
        phis = np.stack(
            [thumbnail_phi(episode[t - j]["cameras"]["agentview"]["rgb"]) for j in range(n)]
        )
        assert cached.last_offsets == uncached.last_offsets == history_offsets(needs, phis)
        prediction = forward(model, [sample_for(model, episode, t, cached.last_offsets[1:])])
        expected = prediction.prediction[0, 0].numpy()
        np.testing.assert_allclose(a[:6], expected[:6], atol=1e-5)
        assert a[6] == float(expected[6] > 0)
    assert len(cached.last_offsets) == 3  # the window filled: two history frames read


@pytest.mark.parametrize(
    ("sampler", "overrides"),
    [
        ("grid", {"history_from_current": True}),
        ("qformer", {"history_from_current": True}),
        ("adaptive", {"history_from_current": True}),
        ("adaptive", {"history_pool": 2}),
        ("adaptive", {"history_from_current": True, "history_pool": 2}),
    ],
)
def test_options_compose_with_the_other_samplers(episode, sampler, overrides):
    thresholds = {"adaptive_frame_threshold": 0.9999, "adaptive_token_threshold": 0.99}
    extra = thresholds if sampler == "adaptive" else {}
    model = budget_model(sampler=sampler, **overrides, **extra)
    cached, uncached = FourDVLAPolicy(model), FourDVLAPolicy(model, cache_history=False)
    for t, obs in enumerate(episode[:4]):
        a, b = cached.step(obs), uncached.step(obs)
        np.testing.assert_allclose(a, b, atol=1e-5)
        expected = forward(model, [sample_for(model, episode, t, cached.last_offsets[1:])])
        np.testing.assert_allclose(a[:6], expected.prediction[0, 0, :6].numpy(), atol=1e-5)


def test_observed_frames_get_the_same_derived_features(episode):
    """A frame taken with observe() has no step of its own: it is encoded afterwards at the
    current size and pooled, as a stepped frame's features are derived."""
    model = budget_model(history_from_current=True, chunk=3)
    shapes = count_encoded(model)
    stepped, observed = FourDVLAPolicy(model), FourDVLAPolicy(model)
    for t, obs in enumerate(episode[:7]):
        a = stepped.step(obs)
        if t % 3 == 0:
            np.testing.assert_allclose(observed.step(obs), a, atol=1e-5)
        else:
            observed.observe(obs)
    for mine, theirs in zip(observed._frames, stepped._frames, strict=True):
        if mine.history.features is not None:
            torch.testing.assert_close(mine.history.features, theirs.history.features)
    assert (1, 3, 224, 224) in shapes and all(s[-1] == 224 for s in shapes)


def test_training_samples_feed_the_model_as_the_policy_does(tmp_path):
    store = EpisodeStore(tmp_path / "store", create=True)
    store.write("ep", make_episode(steps=6, views=("agentview",)))
    model = budget_model(history_from_current=True, history_pool=2)
    dataset = EpisodeDataset(store, model.processor)
    policy = FourDVLAPolicy(model)
    with store.open("ep") as reader:
        for t in range(len(reader)):
            observation = {
                "instruction": reader.instruction,
                "cameras": {"agentview": reader.frame("agentview", t)},
            }
            action = policy.step(observation)
            sample = dataset[t]
            assert all(v.pixels.shape == (3, 224, 224) for v in sample.history)
            assert sample.history_offsets == policy.last_offsets[1:]
            expected = forward(model, [sample]).prediction[0, 0].numpy()
            np.testing.assert_allclose(action[:6], expected[:6], atol=1e-5)
    loss = model.train()(model.processor.collate([sample])).loss  # targets from the dataset
    loss.backward()
    assert model.spatial_embedding.mlp[0].weight.grad.abs().sum() > 0


def test_the_new_fields_survive_save_and_load(tmp_path, episode):
    model = budget_model(history_from_current=True, history_pool=2)
    model.save_pretrained(tmp_path / "ckpt")
    loaded = FourDVLA.from_pretrained(tmp_path / "ckpt")
    assert (loaded.config.history_from_current, loaded.config.history_pool) == (True, 2)
    saved, original = loaded.config.to_dict(), model.config.to_dict()
    del saved["internvl"], original["internvl"]
    assert saved == original
    samples = [sample_for(model, episode, 6, [1, 4]), sample_for(model, episode, 3, [2])]
    assert torch.equal(forward(model, samples).prediction, forward(loaded, samples).prediction)
    assert torch.equal(
        forward(model, samples).history_features, forward(loaded, samples).history_features
    )

    config = model.config.to_dict()
    del config["history_from_current"], config["history_pool"]  # a checkpoint from before
    old = FourDVLAConfig.from_dict(config)
    assert (old.history_from_current, old.history_pool) == (False, 1)
    assert old.tokens_per_history_frame() == 16
