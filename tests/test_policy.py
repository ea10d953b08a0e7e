import copy

import numpy as np
import pytest
import torch
from helpers import make_sample, randomise_spatial_embedding, small_model

from fourdvla.normalize import ActionNormalizer, ActionStatistics
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sampling import memory_bank_sample, thumbnail_phi, uniform_sample

VIEWS = ("agentview", "wrist")


def count_encoded_images(model):
    """Counts images through the vision tower, per call, via a forward hook."""
    calls = []
    model.vlm.vision_tower.register_forward_hook(
        lambda module, args, kwargs, out: calls.append(kwargs["pixel_values"].shape[0]),
        with_kwargs=True,
    )
    return calls


def test_streaming_policy_equals_full_recomputation(episode):
    model = small_model(views=VIEWS)
    randomise_spatial_embedding(model)
    cached, uncached = FourDVLAPolicy(model), FourDVLAPolicy(model, cache_history=False)
    window, k = model.config.window, model.config.num_frames
    for t, obs in enumerate(episode):
        a = cached.step(obs)
        b = uncached.step(obs)
        assert cached.last_offsets == uncached.last_offsets
        np.testing.assert_allclose(a, b, atol=1e-5)

        # Independently: the sampler on thumbnails of the raw frames t, t-1, ... in the window,
        # then the model on a sample built from the raw episode with those offsets.
        n = min(t + 1, window)
        phis = np.stack(
            [thumbnail_phi(episode[t - j]["cameras"]["agentview"]["rgb"]) for j in range(n)]
        )
        offsets = memory_bank_sample(phis, k)
        assert cached.last_offsets == offsets
        with torch.no_grad():
            sample = make_sample(model, episode, t, offsets[1:])
            prediction = model(model.processor.collate([sample])).prediction[0, 0].numpy()
        np.testing.assert_allclose(a[:6], prediction[:6], atol=1e-5)
        assert a[6] == float(prediction[6] > 0)


def test_observed_frames_are_history_like_stepped_ones(episode):
    """Executing a chunk open loop: frames taken with observe() enter the window as if stepped."""
    model = small_model(views=VIEWS, chunk=3)
    randomise_spatial_embedding(model)
    calls = count_encoded_images(model)
    stepped, observed = FourDVLAPolicy(model), FourDVLAPolicy(model)
    for t, obs in enumerate(episode[:7]):
        a = stepped.step(obs)
        if t % 3 == 0:
            b = observed.step(obs)
            assert stepped.last_offsets == observed.last_offsets
            np.testing.assert_allclose(a, b, atol=1e-6)
        else:
            before = len(calls)
            observed.observe(obs)
            assert sum(calls[before:]) <= 1  # at most the previous frame's history encode
    with pytest.raises(ValueError):
        observed.observe({"instruction": "x", "cameras": {}})


def test_cached_steps_encode_only_the_new_frame(episode):
    model = small_model(views=VIEWS)
    calls = count_encoded_images(model)
    policy = FourDVLAPolicy(model)
    for obs in episode[:6]:
        before = len(calls)
        policy.step(obs)
        assert sum(calls[before:]) == len(VIEWS) + 1  # current views + the new history frame

    uncached = FourDVLAPolicy(model, cache_history=False)
    for t, obs in enumerate(episode[:6]):
        before = len(calls)
        uncached.step(obs)
        history = len(uncached.last_offsets) - 1
        assert sum(calls[before:]) == len(VIEWS) + history
        assert history == min(t, model.config.num_frames - 1)

    single = FourDVLAPolicy(small_model(views=VIEWS, num_frames=1))
    calls = count_encoded_images(single.model)
    single.step(episode[0])
    assert sum(calls) == len(VIEWS)


def test_reset_starts_a_new_episode(episode):
    model = small_model(views=VIEWS)
    policy = FourDVLAPolicy(model)
    first = [policy.step(obs) for obs in episode[:4]]
    policy.reset()
    assert policy.last_offsets == []
    again = [policy.step(obs) for obs in episode[:4]]
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    assert policy.last_offsets[0] == 0 and max(policy.last_offsets) <= 3


def test_early_steps_and_uniform_sampler(episode):
    model = small_model(sampler="uniform", window=6, num_frames=3)
    policy = FourDVLAPolicy(model)
    for t, obs in enumerate(episode):
        policy.step(obs)
        assert policy.last_offsets == uniform_sample(min(t + 1, 6), 3)


def test_flipped_views_give_the_same_actions(episode):
    # Users flip LIBERO's upside-down renders with image[::-1]: views with negative strides.
    model = small_model(views=VIEWS)
    plain, flipped = FourDVLAPolicy(model), FourDVLAPolicy(model)
    for obs in episode[:4]:
        turned = copy.deepcopy(obs)
        for camera in turned["cameras"].values():
            camera["rgb"] = np.ascontiguousarray(camera["rgb"][::-1])[::-1]
            camera["depth"] = np.ascontiguousarray(camera["depth"][::-1])[::-1]
        np.testing.assert_array_equal(flipped.step(turned), plain.step(obs))


def test_custom_phi_is_used(episode):
    seen = []

    def brightness(rgb):
        seen.append(rgb.shape)
        return np.array([rgb.mean(), 1.0])

    policy = FourDVLAPolicy(small_model(), phi=brightness)
    for obs in episode[:5]:
        policy.step(obs)
    assert seen == [episode[0]["cameras"]["agentview"]["rgb"].shape] * 5
    phis = np.stack([brightness(episode[4 - j]["cameras"]["agentview"]["rgb"]) for j in range(5)])
    assert policy.last_offsets == memory_bank_sample(phis, 3)


def test_actions_are_unnormalised_and_chunked(episode):
    rng = np.random.default_rng(0)
    raw = rng.normal(0, [0.01, 0.01, 0.01, 0.1, 0.1, 0.1, 1], (500, 7))
    raw[:, 6] = rng.integers(0, 2, 500)
    stats = ActionStatistics.from_actions(raw)
    model = small_model(chunk=4)
    model.processor.normalizer = ActionNormalizer("bounds_q99", stats)
    policy = FourDVLAPolicy(model)
    chunk = policy.step(episode[0])
    assert chunk.shape == (4, 7) and chunk.dtype == np.float32
    assert np.all(chunk[:, :6] >= np.array(stats.q01[:6]) - 1e-6)
    assert np.all(chunk[:, :6] <= np.array(stats.q99[:6]) + 1e-6)
    assert set(np.unique(chunk[:, 6])) <= {0.0, 1.0}


def test_bad_observation_is_refused_without_disturbing_the_episode(episode):
    model = small_model(views=VIEWS)
    reference = FourDVLAPolicy(model)
    expected = [reference.step(obs) for obs in episode[:3]]
    policy = FourDVLAPolicy(model)
    policy.step(episode[0])
    bad = copy.deepcopy(episode[1])
    bad["cameras"]["wrist"]["K"] = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"cameras\['wrist'\]\['K'\]"):
        policy.step(bad)
    missing = {"cameras": episode[1]["cameras"]}
    with pytest.raises(ValueError, match="instruction"):
        policy.step(missing)
    no_wrist = {**episode[1], "cameras": {"agentview": episode[1]["cameras"]["agentview"]}}
    with pytest.raises(ValueError, match=r"cameras\['wrist'\]: missing"):
        policy.step(no_wrist)
    np.testing.assert_array_equal(policy.step(episode[1]), expected[1])
    np.testing.assert_array_equal(policy.step(episode[2]), expected[2])
