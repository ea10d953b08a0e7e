"""Roll out the scripted expert (or given actions) without rendering, then render the states.

Physics is about 19 ms a step and, with software OpenGL, each camera render 120-150 ms
(``benchmarks/sim_throughput.py``), so an episode is first simulated keeping the simulator state
before each action, and only the frames to keep are rendered, by setting those states again.
``fourdvla.data.libero`` makes episodes of them and writes them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fourdvla.sim.expert import expert_for_task


@dataclass(frozen=True)
class Rollout:
    """An episode's simulator states before each action (T, S), its project actions (T, 7)
    and whether the task succeeded."""

    states: np.ndarray
    actions: np.ndarray
    success: bool


def rollout(env, init_state: int, seed: int = 0, actions: np.ndarray | None = None) -> Rollout:
    """Reset ``env`` to ``init_state`` (seeded) and run the expert, or replay ``actions``
    (T, 7) project actions, until success or the step limit, without rendering."""
    env.reset(init_state, seed=seed, render=False)
    expert = None
    if actions is None:
        expert = expert_for_task(env.suite, env.task_index, env.raw)
        expert.reset(env.raw)  # after the wait steps: the objects have settled
    states, taken = [], []
    success = False
    for t in range(env.max_steps):
        if actions is not None:
            if t >= len(actions):
                break
            action = np.asarray(actions[t], dtype=np.float64)
        else:
            action = env.from_libero_action(expert.act(env.raw))
        states.append(env.get_state())
        taken.append(action)
        _, success, done = env.step(action, render=False)
        if done:
            break
    return Rollout(np.stack(states), np.stack(taken).astype(np.float32), success)


def render_states(
    env, states: np.ndarray, place_cameras: Callable[[], None] | None = None
) -> tuple[dict[str, dict[str, np.ndarray]], np.ndarray]:
    """Render every requested camera at each state. Returns per camera stacked rgb, depth, K,
    cam_to_base, and the (T, 8) proprio. ``place_cameras`` runs after each state is set, before
    the renders (to move cameras that follow the hand)."""
    frames: dict[str, dict[str, list]] = {name: {} for name in env.cameras}
    proprio = []
    for state in states:
        env.set_state(state)
        if place_cameras is not None:
            place_cameras()
        for name in env.cameras:
            for key, value in env.camera(name).items():
                frames[name].setdefault(key, []).append(value)
        proprio.append(env.proprio())
    stacked = {name: {k: np.stack(v) for k, v in parts.items()} for name, parts in frames.items()}
    return stacked, np.stack(proprio)
