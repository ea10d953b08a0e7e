"""History frame selection: memory bank sampling (Algorithm 1 of the paper) and uniform sampling.

Frames are named by their offset j into the window: offset 0 is the current frame t, offset j is
frame t - j, and a window of n frames holds offsets 0 .. n - 1. Both samplers return offsets, the
current frame first, and count the current frame in k ("5 history frames + current" is k = 6).

The feature extractor phi is pluggable. The default, :func:`thumbnail_phi`, is a zero-mean
16 x 16 colour thumbnail, so cosine similarity between two frames is their normalised
cross-correlation. It is the default because it needs no model: the data pipeline can compute and
cache it once per episode on CPU workers, the streaming policy computes the very same numbers at
run time (train and test agree by construction), and it costs well under a millisecond per frame.
``FourDVLAPolicy(phi=...)`` takes another extractor for sampling studies at inference; training
samples with the thumbnail phi stored in each episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

if TYPE_CHECKING:  # a runtime import would load the model package (transformers) with the data
    from fourdvla.model.configuration import DataNeeds

Similarity = Callable[[np.ndarray, np.ndarray], float]

THUMBNAIL_SIZE = 16


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine similarity of two feature vectors (0 when either is all zeros)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))


def thumbnail_phi(rgb: np.ndarray) -> np.ndarray:
    """Default phi: an area-averaged 16 x 16 RGB thumbnail in [0, 1], minus its mean, flattened.

    Args:
        rgb: (..., H, W, 3) uint8 images.

    Returns:
        (..., 768) float32 features.
    """
    x = torch.as_tensor(np.asarray(rgb))
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0
    x = F.adaptive_avg_pool2d(x, THUMBNAIL_SIZE).reshape(x.shape[0], -1)
    x = x - x.mean(dim=1, keepdim=True)
    return x.reshape(*lead, -1).numpy()


def memory_bank_sample(
    features: Sequence[np.ndarray] | np.ndarray, k: int, similarity: Similarity = cosine
) -> list[int]:
    """Algorithm 1 (memory bank sampling): pick k informative frames out of a window.

    The kept list H starts with the current frame and is filled going back in time. S[i] holds the
    similarity of H[i] to the frame kept before it. Once H is full, a new frame that is less
    similar to the last kept frame than the most redundant kept pair (max S) replaces the middle
    frame of that pair; otherwise it replaces the last kept frame. Comparisons are strict.

    Two slips of the printed algorithm are resolved as its comments say: the last branch reads
    H[-2] and the new frame (it prints H[t - j]), and it *replaces* the last similarity entry
    instead of appending one, so S stays as long as H.

    Args:
        features: (n, d) phi features, row j for frame t - j (row 0 is the current frame).
        k: number of frames to keep, the current frame included (k >= 1).
        similarity: similarity of two feature rows; higher means more alike.

    Returns:
        The k (or n, if n <= k) kept offsets j, in the order Algorithm 1 builds H, starting with 0.
    """
    n = len(features)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if n < 1:
        raise ValueError("features: the window holds no frame")
    if k == 1:
        return [0]
    kept = [0]
    sims = [-np.inf]
    for j in range(1, n):
        s = similarity(features[kept[-1]], features[j])
        if len(kept) < k:
            kept.append(j)
            sims.append(s)
            continue
        m = int(np.argmax(sims))
        if s < sims[m]:
            # Drop kept[m], the frame most similar to its predecessor, and re-link its neighbours.
            kept.append(j)
            sims.append(s)
            sims[m + 1] = similarity(features[kept[m - 1]], features[kept[m + 1]])
            del kept[m]
            del sims[m]
        else:
            # The new frame is redundant with the last kept one: keep the older of the two.
            sims[-1] = similarity(features[kept[-2]], features[j])
            kept[-1] = j
    return kept


def uniform_sample(n: int, k: int) -> list[int]:
    """The baseline: k offsets spread evenly over a window of n frames, 0 first (all if n <= k)."""
    if k < 1 or n < 1:
        raise ValueError(f"need n >= 1 and k >= 1, got n={n}, k={k}")
    if n <= k:
        return list(range(n))
    if k == 1:
        return [0]
    return sorted({round(x) for x in np.linspace(0, n - 1, k)})


def history_offsets(needs: DataNeeds, recent_phi: np.ndarray) -> list[int]:
    """The offsets kept at step t by the model's sampler, 0 first: the one choice the training
    dataset and the streaming policy both make, so training and inference see alike histories.

    "mbs" runs Algorithm 1 on the phi features; "uniform" and the per-frame compressors ("grid",
    "qformer") spread k offsets evenly over the window (k = n gives every frame, as the paper's
    Grid Pooling does); "adaptive" passes every frame of the window (the model drops the
    redundant ones, keeping at most k - 1), or none when k = 1; "single" has a window of one
    frame (``FourDVLAConfig.data_needs``), so only offset 0.

    Args:
        needs: the model's ``DataNeeds`` (sampler, window, num_frames).
        recent_phi: (m, d) phi features of the episode's frames up to t, newest first (row j is
            frame t - j); the window is the first ``min(m, needs.window)`` rows.
    """
    n = min(len(recent_phi), needs.window)
    if needs.sampler in ("uniform", "grid", "qformer"):
        return uniform_sample(n, needs.num_frames)
    if needs.sampler == "adaptive":
        return list(range(n)) if needs.num_frames > 1 else [0]
    return memory_bank_sample(recent_phi[:n], needs.num_frames)
