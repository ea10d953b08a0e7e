"""The smoke run (``fourdvla smoke``): a random-init 4D-VLA's streaming policy on a synthetic
calibrated RGB-D episode, with its build time, per-step latency and actions."""

from __future__ import annotations

import time

import numpy as np
import torch

from fourdvla.model import FourDVLA
from fourdvla.policy import FourDVLAPolicy
from fourdvla.synthetic import synthetic_episode


def smoke_run(
    preset: str = "tiny",
    steps: int = 12,
    views: tuple[str, ...] = ("agentview", "wrist"),
    window: int = 20,
    num_frames: int = 6,
    size: tuple[int, int] = (240, 320),
    dtype: str = "float32",
) -> dict:
    """Build ``preset`` and step its policy through ``steps`` synthetic observations of ``size``
    (H, W) seen from ``views``. Returns the parameter count, the build time (s) and per step the
    latency (ms), the history offsets chosen and the action (``actions``: one row per step),
    with the first and the median step (ms); the median leaves out the first step, which warms
    up, unless it is the only one."""
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    start = time.perf_counter()
    model = FourDVLA.from_preset(
        preset, dtype=getattr(torch, dtype), views=views, window=window, num_frames=num_frames
    )
    build_s = time.perf_counter() - start
    episode = synthetic_episode(steps=steps, size=size, views=views)
    policy = FourDVLAPolicy(model)
    step_ms, offsets, actions = [], [], []
    for observation in episode:
        tick = time.perf_counter()
        action = policy.step(observation)
        step_ms.append((time.perf_counter() - tick) * 1e3)
        offsets.append(list(policy.last_offsets[1:]))
        actions.append(action)
    return {
        "parameters": sum(p.numel() for p in model.parameters()),
        "build_s": build_s,
        "step_ms": step_ms,
        "history_offsets": offsets,
        "actions": np.stack(actions),
        "first_step_ms": step_ms[0],
        "median_step_ms": float(np.median(step_ms[1:] or step_ms)),
    }
