import dataclasses

import numpy as np
import pytest

from fourdvla.normalize import ActionNormalizer, ActionStatistics


def make_actions(rng, n=2000):
    a = np.zeros((n, 7))
    a[:, :3] = rng.normal(0, 0.3, (n, 3))
    a[:, 3] = rng.uniform(-0.1, 0.1, n)
    a[:, 4] = 0.0  # a rotation axis this task never uses
    a[:, 5] = 1e-7 * rng.normal(size=n)  # or uses only as noise
    a[:, 6] = rng.integers(0, 2, n)
    return a


def test_statistics_against_numpy():
    rng = np.random.default_rng(0)
    a = make_actions(rng)
    stats = ActionStatistics.from_actions(a)
    np.testing.assert_allclose(stats.q01, np.quantile(a, 0.01, axis=0))
    np.testing.assert_allclose(stats.q99, np.quantile(a, 0.99, axis=0))
    np.testing.assert_allclose(stats.mean, a.mean(0))
    assert stats.count == len(a)
    with pytest.raises(ValueError, match="actions"):
        ActionStatistics.from_actions(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="finite"):
        ActionStatistics.from_actions(np.full((3, 7), np.nan))


def test_bounds_q99_maps_to_unit_range_clips_and_round_trips():
    rng = np.random.default_rng(1)
    a = make_actions(rng)
    norm = ActionNormalizer("bounds_q99", ActionStatistics.from_actions(a))
    y = norm.normalize(a)
    assert y.dtype == np.float32 and y.shape == a.shape
    assert np.abs(y[:, :6]).max() <= 1.0
    np.testing.assert_array_equal(y[:, 6], a[:, 6])  # gripper untouched
    low, high = np.array(norm.stats.q01), np.array(norm.stats.q99)
    inside = np.all((a[:, :4] >= low[:4]) & (a[:, :4] <= high[:4]), axis=1)
    back = norm.unnormalize(y)
    np.testing.assert_allclose(back[inside, :4], a[inside, :4], atol=1e-6)
    np.testing.assert_allclose(
        y[:, 0], np.clip(2 * (a[:, 0] - low[0]) / (high[0] - low[0]) - 1, -1, 1), atol=1e-6
    )


def test_tiny_ranges_are_guarded():
    rng = np.random.default_rng(2)
    a = make_actions(rng)
    norm = ActionNormalizer("bounds_q99", ActionStatistics.from_actions(a))
    y = norm.normalize(a)
    assert np.all(y[:, 4:6] == 0.0)  # no division by a ~0 range
    back = norm.unnormalize(np.ones((1, 7)))
    assert back[0, 4] == pytest.approx(0.0)
    assert abs(back[0, 5]) < 1e-6


def test_droid_scaling():
    a = np.array([[0.01, -0.02, 0.03, 0.1, -0.2, 0.3, 1.0]])
    norm = ActionNormalizer("droid_scale")
    y = norm.normalize(a)
    np.testing.assert_allclose(y[0], [0.15, -0.3, 0.45, 0.5, -1.0, 1.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(norm.unnormalize(y), a, rtol=1e-6)


def test_json_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    norm = ActionNormalizer("bounds_q99", ActionStatistics.from_actions(make_actions(rng)))
    norm.save(tmp_path / "stats.json")
    loaded = ActionNormalizer.load(tmp_path / "stats.json")
    assert loaded == norm
    x = rng.normal(size=(5, 7))
    np.testing.assert_array_equal(loaded.normalize(x), norm.normalize(x))
    droid = ActionNormalizer("droid_scale")
    assert ActionNormalizer.from_dict(droid.to_dict()) == droid


def test_bad_configuration():
    with pytest.raises(ValueError, match="mode"):
        ActionNormalizer("minmax")
    with pytest.raises(ValueError, match="stats"):
        ActionNormalizer("bounds_q99")
    with pytest.raises(ValueError, match="last dimension"):
        ActionNormalizer("droid_scale").normalize(np.zeros((2, 6)))
    with pytest.raises(ValueError, match="scale"):
        ActionNormalizer("droid_scale", scale=(15.0, 5.0))
    stats = ActionStatistics.from_actions(np.zeros((4, 7)))
    short = dataclasses.replace(stats, q99=stats.q99[:5])
    with pytest.raises(ValueError, match=r"stats\.q99"):
        ActionNormalizer("bounds_q99", short)
