"""The embedding-scale probe's measures against a direct computation."""

import numpy as np
import pytest
import torch

from fourdvla.experiments.probes.embedding_scale import measures


def test_a_linear_embedding_against_numpy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(8, 3))
    points = rng.uniform(-0.5, 0.5, size=(50, 3))  # metres, robot base frame
    features = rng.normal(size=(20, 8))
    got = measures(
        lambda p: p @ torch.as_tensor(A).T,
        torch.as_tensor(points),
        torch.as_tensor(features),
    )
    turned = points @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]).T  # 90 degrees about z
    size = np.linalg.norm(points @ A.T, axis=1).mean()
    assert got["ratio"] == pytest.approx(size / np.linalg.norm(features, axis=1).mean())
    centred = (points - points.mean(axis=0)) @ A.T
    assert got["varying"] == pytest.approx(np.linalg.norm(centred, axis=1).mean() / size)
    change = (turned - points) @ A.T
    assert got["turned"] == pytest.approx(np.linalg.norm(change, axis=1).mean() / size)


def test_an_embedding_blind_to_where_a_point_is_varies_by_nothing():
    points = torch.rand(30, 3)
    bias = lambda p: torch.ones(len(p), 4)  # noqa: E731
    got = measures(bias, points, torch.ones(10, 4))
    assert got == pytest.approx({"ratio": 1.0, "varying": 0.0, "turned": 0.0})
    # Blind to the turn about z, not to height: it varies, and the turn changes nothing.
    height = lambda p: p[:, 2:3].repeat(1, 4)  # noqa: E731
    got = measures(height, points, torch.ones(10, 4))
    assert got["varying"] > 0.1 and got["turned"] == pytest.approx(0.0, abs=1e-6)
