"""Metric depth from a rectified stereo pair with OpenCV's semi-global block matcher (SGBM).

For rectified images (same K, image rows aligned, the right camera ``baseline`` metres along the
left camera's +x axis, OpenCV axes), a left pixel at disparity d pixels has z-depth
``fx * baseline / d`` metres. Pixels without a trustworthy match become missing (0), never
zero-metre points: SGBM's own invalid marks (no match, the left border where the disparity range
leaves the right image, uniqueness failures, speckles) and pixels failing its left-right
consistency check, plus depths outside ``[min_depth, max_depth]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StereoMatcher:
    """SGBM settings. The disparity search range follows from the nearest depth expected:
    ``fx * baseline / min_depth`` pixels, rounded up to a multiple of 16 (at most
    ``max_disparities``).

    Attributes:
        min_depth, max_depth: metres; depths outside become missing.
        block_size: matching window (odd, pixels).
        uniqueness: percent by which the best match must beat the second best.
        lr_tolerance: pixels of disagreement allowed between the left and right disparity maps.
        speckle_window, speckle_range: regions of fewer pixels, or varying more (disparity
            pixels), are removed as speckles.
        max_disparities: the search range's cap, pixels.
    """

    min_depth: float = 0.3
    max_depth: float = 4.0
    block_size: int = 5
    uniqueness: int = 10
    lr_tolerance: int = 1
    speckle_window: int = 100
    speckle_range: int = 2
    max_disparities: int = 256

    def __post_init__(self):
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(f"min_depth {self.min_depth} / max_depth {self.max_depth}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size: must be odd and positive, got {self.block_size}")

    def scale(self, fx: float, baseline: float) -> int:
        """The power-of-two factor images are shrunk by before matching, so that the nearest
        depth's disparity fits in ``max_disparities`` (1 when it already does)."""
        factor = 1
        while fx * baseline / self.min_depth / factor > self.max_disparities:
            factor *= 2
        return factor

    def disparities(self, fx: float, baseline: float) -> int:
        """The search range, pixels of the images as matched (after ``scale``)."""
        needed = fx * baseline / self.min_depth / self.scale(fx, baseline)
        return int(min(self.max_disparities, 16 * math.ceil(needed / 16)))


def stereo_depth(
    left: np.ndarray,
    right: np.ndarray,
    fx: float,
    baseline: float,
    matcher: StereoMatcher = StereoMatcher(),
) -> np.ndarray:
    """(H, W) float32 z-depth in metres of the left image, 0 where missing.

    Args:
        left, right: (H, W, 3) uint8 rectified RGB images of the same size.
        fx: focal length of the rectified images, pixels.
        baseline: distance between the two optical centres, metres (> 0).

    When the nearest depth wanted needs more disparity than ``max_disparities`` (a wrist camera
    at full resolution), the pair is matched at 1/2, 1/4, ... of its size and the depth map
    brought back to full size (nearest neighbour, so missing pixels stay missing): a capped
    search would match near surfaces wrongly, not leave them out.
    """
    import cv2  # the droid extra

    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape:
        raise ValueError(f"stereo frames of unequal size: left {left.shape}, right {right.shape}")
    if left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
        raise ValueError(f"stereo frames must be (H, W, 3) uint8, got {left.shape} {left.dtype}")
    if not (fx > 0 and baseline > 0):
        raise ValueError(f"fx ({fx}) and baseline ({baseline}) must be positive")
    height, width = left.shape[:2]
    factor = matcher.scale(fx, baseline)
    if factor > 1:
        size = (max(1, width // factor), max(1, height // factor))
        left, right = (cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in (left, right))
        fx = fx * size[0] / width
    block = matcher.block_size
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=matcher.disparities(fx, baseline),
        blockSize=block,
        P1=8 * 3 * block * block,  # OpenCV's suggested smoothness penalties for 3 channels
        P2=32 * 3 * block * block,
        disp12MaxDiff=matcher.lr_tolerance,
        uniquenessRatio=matcher.uniqueness,
        speckleWindowSize=matcher.speckle_window,
        speckleRange=matcher.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    # SGBM leaves the left ``numDisparities`` columns without a value; padding both images on
    # the left lets pixels there whose match lies inside the right image get one.
    pad = sgbm.getNumDisparities()
    padded = [
        cv2.copyMakeBorder(np.ascontiguousarray(im[..., ::-1]), 0, 0, pad, 0, cv2.BORDER_CONSTANT)
        for im in (left, right)
    ]
    disparity = sgbm.compute(*padded)[:, pad:].astype(np.float32)
    disparity /= 16.0  # fixed point, 4 fractional bits
    with np.errstate(divide="ignore"):
        depth = np.where(disparity > 0, fx * baseline / disparity, 0.0)
    ok = (depth >= matcher.min_depth) & (depth <= matcher.max_depth)
    depth = np.where(ok, depth, 0.0).astype(np.float32)
    if factor > 1:
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    return depth


def depth_error(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Absolute error in metres over pixels valid in both (median, 90th percentile) and the
    fraction of the truth's valid pixels the estimate covers."""
    estimate, truth = np.asarray(estimate), np.asarray(truth)
    has_truth = np.isfinite(truth) & (truth > 0)
    both = has_truth & np.isfinite(estimate) & (estimate > 0)
    err = np.abs(estimate[both] - truth[both])
    return {
        "median_m": float(np.median(err)) if err.size else math.nan,
        "p90_m": float(np.percentile(err, 90)) if err.size else math.nan,
        "valid_fraction": float(both.sum() / max(1, has_truth.sum())),
    }
