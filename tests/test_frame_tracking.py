"""The frame-tracking probe: the counterfactual it rests on (3D points turned, nothing else)
and its measurement on a saved run, whose dataset it rebuilds from the run's recipe."""

import json

import numpy as np
import pytest
import torch
from helpers import make_episode
from scipy.spatial.transform import Rotation

from fourdvla.data.chaos import FrameChaos
from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.experiments.probes import frame_tracking
from fourdvla.model import FourDVLA
from fourdvla.train import get_recipe

SMALL = {"current_size": (56, 56), "history_size": (28, 28), "window": 4, "num_frames": 2}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("tracking") / "store", create=True)
    for i in range(2):
        episode = make_episode(steps=8, seed=i, views=("agentview",))
        episode.metadata["action_rotation"] = "rotvec"
        store.write(f"ep{i}", episode)
    return store


def model(**overrides):
    return FourDVLA.from_preset("tiny", views=("rig",), chunk=2, **SMALL, **overrides)


def test_turned_points_turn_every_point_about_base_z_and_nothing_else(store):
    chaos = FrameChaos(rotation_deg=30, translation_m=0.5, seed=2)
    processor = model().processor
    plain = EpisodeDataset(store, processor, view_pool=("agentview",), chaos=chaos)
    turned = EpisodeDataset(
        store, processor, view_pool=("agentview",), chaos=frame_tracking.TurnedPoints(chaos, 90)
    )
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    a, b = plain[10], turned[10]
    torch.testing.assert_close(a.actions, b.actions)
    for want, got in zip(a.current + a.history, b.current + b.history, strict=True):
        torch.testing.assert_close(got.pixels, want.pixels)
        mask = want.point_mask
        assert torch.equal(got.point_mask, mask)
        expected = want.points[mask].double().numpy() @ turn.T
        np.testing.assert_allclose(got.points[mask].numpy(), expected, atol=1e-5)


def test_swapped_offsets_keep_each_pairs_rotation_and_take_the_donors_translation(store):
    chaos = FrameChaos(rotation_deg=30, translation_m=0.5, seed=2)
    processor = model().processor
    plain = EpisodeDataset(store, processor, view_pool=("agentview",))
    donor = {("ep1", "agentview"): ("ep0", "agentview"), ("ep0", "agentview"): ("ep1", "agentview")}
    swapped = EpisodeDataset(
        store,
        processor,
        view_pool=("agentview",),
        chaos=frame_tracking.SwappedOffsets(chaos, donor),
    )
    q, _ = chaos.frame("ep1", "agentview")
    _, t = chaos.frame("ep0", "agentview")
    a, b = plain[10], swapped[10]  # ep1, step 2
    expected_labels = swapped.normalizer.normalize(
        chaos.actions("ep1", "agentview", store.open("ep1").actions, "rotvec")[[2, 3]]
    )
    np.testing.assert_allclose(b.actions.numpy(), expected_labels, atol=1e-6)
    for want, got in zip(a.current + a.history, b.current + b.history, strict=True):
        mask = want.point_mask
        expected = want.points[mask].double().numpy() @ q.as_matrix().T + t
        np.testing.assert_allclose(got.points[mask].numpy(), expected, atol=1e-4)


def test_angles_wrap_and_the_slope_is_through_the_origin():
    np.testing.assert_allclose(frame_tracking.wrap([190.0, -190.0, 45.0]), [-170.0, 170.0, 45.0])
    np.testing.assert_allclose(frame_tracking.xy_angle(np.array([[0.0, 2.0, 5.0]])), [90.0])
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-90, 90, (2, 50))
    (sa, ea), (sb, eb) = frame_tracking.slopes(0.5 * a - 2.0 * b, a, b)
    assert (sa, sb) == (pytest.approx(0.5), pytest.approx(-2.0))
    assert ea < 1e-9 and eb < 1e-9  # an exact fit
    noisy = 0.5 * a + rng.normal(0, 10, 50)
    [(s, e)] = frame_tracking.slopes(noisy, a)
    assert abs(s - 0.5) < 3 * e and 0.01 < e < 0.1  # the error of a 10-degree noise over 50


def test_an_embedding_at_its_zero_start_is_not_steered_by_the_points_and_a_trained_one_is(
    store, tmp_path
):
    recipe = get_recipe("demo-cpu").override(
        ["view_pool=agentview", "chaos_rotation_deg=90", "chaos_translation_m=0.5", "seed=0"]
    )
    results = {}
    for name, scale in (("fresh", 0.0), ("moved", 1.0)):
        torch.manual_seed(0)
        m = model()
        last = m.spatial_embedding.mlp[-1]
        assert not last.weight.any()  # the embedding starts at zero
        with torch.no_grad():
            last.weight.normal_(0, scale)
        m.save_pretrained(tmp_path / name / "model")
        (tmp_path / name / "recipe.json").write_text(json.dumps(recipe.to_dict()))
        results[name] = frame_tracking.measure(tmp_path / name, store, 16, False, 4)
    fresh, moved = results["fresh"], results["moved"]
    assert fresh["samples"] == moved["samples"] == 8  # the smaller half of labels left out
    assert fresh["points_turned_slope"] == 0.0
    assert fresh["offsets_swapped"]["mean_abs_change_deg"] == 0.0
    assert all(v == 0.0 for v in fresh["points_turned_mean_deg"].values())
    assert any(abs(v) > 0.1 for v in moved["points_turned_mean_deg"].values())
    assert moved["offsets_swapped"]["mean_abs_change_deg"] > 0.1
    held_out = frame_tracking.measure(tmp_path / "moved", store, 16, False, 4, chaos_seed=5)
    assert (held_out["frames"], held_out["chaos_seed"], moved["frames"]) == (
        "held out",
        5,
        "trained",
    )
    assert held_out["training_fit_slope"] != moved["training_fit_slope"]  # other frames
    ablated = frame_tracking.measure(tmp_path / "moved", store, 16, True, 4)
    assert not ablated["spatial"] and "points_turned_slope" not in ablated
    assert ablated["training_fit_slope"] == pytest.approx(fresh["training_fit_slope"], abs=1e-4)
