import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fourdvla.model.configuration import FourDVLAConfig
from fourdvla.sampling import (
    cosine,
    history_offsets,
    memory_bank_sample,
    thumbnail_phi,
    uniform_sample,
)


def cosine_of(fa, fb):
    return float(np.dot(fa, fb) / (np.linalg.norm(fa) * np.linalg.norm(fb) + 1e-12))


def algorithm_1(t, images, k, phi, compare=cosine_of):
    """Algorithm 1 as printed, in timestamps, with its slips fixed as its comments say.

    ``images`` maps timestamp -> image for t - n + 1 .. t. Returns timestamps.
    """

    def similarity(a, b):
        return compare(phi(images[a]), phi(images[b]))

    n = len(images)
    H = [t]  # start with the current frame
    S = [-np.inf]  # similarity list
    for j in range(1, n):
        s = similarity(H[-1], t - j)
        if len(H) < k:
            H.append(t - j)
            S.append(s)
        else:
            m = int(np.argmax(S))
            if s < S[m]:  # insert and reorganize
                H.append(t - j)
                S.append(s)
                s_prime = similarity(H[m - 1], H[m + 1])
                H.pop(m)
                S[m + 1] = s_prime
                S.pop(m)
            else:  # replace the last frame
                s_prime = similarity(H[-2], t - j)
                H.pop()
                H.append(t - j)
                S[-1] = s_prime
    return H


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 30),
    k=st.integers(2, 10),
    d=st.integers(1, 6),
    seed=st.integers(0, 2**31),
    quantised=st.booleans(),
)
def test_memory_bank_sampling_matches_algorithm_1(n, k, d, seed, quantised):
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(n, d))
    if quantised:  # many exact ties, to exercise the strict comparisons
        features = np.round(features)
    t = 100
    images = {t - j: features[j] for j in range(n)}
    expected = [t - ts for ts in algorithm_1(t, images, k, phi=lambda x: x)]
    got = memory_bank_sample(features, k)
    assert got == expected
    assert got[0] == 0
    assert len(got) == min(n, k) == len(set(got))
    assert all(0 <= j < n for j in got)
    if n <= k:
        assert got == list(range(n))
    else:  # both branches end by keeping t - j: the window's oldest frame, as uniform keeps it
        assert got[-1] == n - 1 == uniform_sample(n, k)[-1]


def test_memory_bank_sampling_drops_redundant_frames_and_keeps_the_rare_one():
    # A stationary robot (frames 0-8 and 10-19 look alike) and one distinct frame at offset 9.
    still, event = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    features = np.stack([still + 0.01 * j * np.array([0, 1]) for j in range(20)])
    features[9] = event
    kept = memory_bank_sample(features, 4)
    assert 9 in kept
    assert 9 not in uniform_sample(20, 4)


def test_memory_bank_sampling_edge_cases():
    assert memory_bank_sample(np.ones((5, 3)), 1) == [0]
    assert memory_bank_sample(np.ones((1, 3)), 6) == [0]
    with pytest.raises(ValueError):
        memory_bank_sample(np.ones((5, 3)), 0)
    with pytest.raises(ValueError):
        memory_bank_sample(np.ones((0, 3)), 3)


def test_custom_similarity_is_used():
    features = np.random.default_rng(3).normal(size=(12, 2))
    neg_distance = lambda a, b: -float(np.linalg.norm(a - b))  # noqa: E731
    kept = memory_bank_sample(features, 4, similarity=neg_distance)
    images = {100 - j: features[j] for j in range(12)}
    expected = algorithm_1(100, images, 4, phi=lambda x: x, compare=neg_distance)
    assert kept == [100 - ts for ts in expected]
    assert kept != memory_bank_sample(features, 4)  # so the similarity made the difference


@given(n=st.integers(1, 50), k=st.integers(1, 12))
def test_uniform_sample(n, k):
    got = uniform_sample(n, k)
    assert got[0] == 0 and len(got) == min(n, k) == len(set(got))
    assert got == sorted(got) and all(0 <= j < n for j in got)
    if 1 < k < n:
        assert got[-1] == n - 1
        gaps = np.diff(got)
        assert gaps.max() - gaps.min() <= 1


def test_thumbnail_phi():
    rng = np.random.default_rng(0)
    image = rng.integers(20, 200, (120, 160, 3), dtype=np.uint8)
    phi = thumbnail_phi(image)
    assert phi.shape == (768,) and phi.dtype == np.float32
    assert abs(phi.mean()) < 1e-6
    assert cosine(phi, thumbnail_phi(image)) == pytest.approx(1.0)
    brighter = (image.astype(int) + 30).astype(np.uint8)
    assert cosine(phi, thumbnail_phi(brighter)) == pytest.approx(1.0, abs=1e-6)
    other = rng.integers(20, 200, (120, 160, 3), dtype=np.uint8)
    assert cosine(phi, thumbnail_phi(other)) < 0.5
    assert thumbnail_phi(np.stack([image, other])).shape == (2, 768)
    assert cosine(np.zeros(3), np.ones(3)) == 0.0


@pytest.mark.parametrize("sampler", ["mbs", "uniform"])
def test_history_offsets_read_the_window_of_the_newest_frames(sampler):
    needs = FourDVLAConfig.from_preset("tiny", window=6, num_frames=3, sampler=sampler).data_needs()
    features = np.random.default_rng(3).normal(size=(15, 8))  # row j: frame t - j
    got = history_offsets(needs, features)
    assert got == history_offsets(needs, features[:6])  # frames beyond the window play no part
    if sampler == "mbs":
        assert got == memory_bank_sample(features[:6], 3)
    else:
        assert got == uniform_sample(6, 3) == [0, 2, 5]
    assert history_offsets(needs, features[:2]) == [0, 1]  # early steps: the frames so far
