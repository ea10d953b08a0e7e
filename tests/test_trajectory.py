"""The paper's DROID preprocessing rules on crafted trajectories."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fourdvla.data.trajectory import (
    Preprocessing,
    Trajectory,
    delta_actions,
    select,
    stationary_mask,
    uniform_indices,
)


def moving(steps: int, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    position = np.cumsum(rng.normal(0, 0.01, (steps, 3)), axis=0)
    euler = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.02, (steps, 3)), axis=0)).as_euler("xyz")
    gripper = np.clip(np.linspace(-1, 2, steps), 0, 1)
    return Trajectory(np.concatenate([position, euler], 1), gripper, np.arange(steps) / 15)


def with_holds(trajectory: Trajectory, holds: dict[int, int]) -> Trajectory:
    """Repeat state i holds[i] extra times (a stationary run after i)."""
    order = np.concatenate([[i] * (1 + holds.get(i, 0)) for i in range(len(trajectory))])
    return Trajectory(
        trajectory.ee_pose[order], trajectory.gripper[order], np.arange(len(order)) / 15
    )


def test_stationary_runs_are_removed_and_counted():
    base = moving(30)
    held = with_holds(base, {0: 4, 10: 7, 29: 3})
    mask = stationary_mask(held, 1e-4)
    assert mask.sum() == 14 and not mask[0]
    result = select(held, Preprocessing(downsample_to=None))
    assert result.stationary_removed == 14 and result.downsampled_away == 0
    # What remains is the original motion: 30 states, 29 actions.
    np.testing.assert_allclose(held.ee_pose[result.steps], base.ee_pose[:-1])
    np.testing.assert_allclose(result.actions, delta_actions(base, np.arange(30)), atol=1e-6)
    kept_all = select(held, Preprocessing(remove_stationary=False, downsample_to=None))
    assert kept_all.stationary_removed == 0 and len(kept_all.steps) == len(held) - 1


def test_euler_wrap_is_not_motion():
    pose = np.zeros((3, 6))
    pose[:, 3] = [np.pi, -np.pi, np.pi]  # the same rotation written two ways
    trajectory = Trajectory(pose, np.zeros(3), np.arange(3.0))
    assert stationary_mask(trajectory, 1e-6).tolist() == [False, True, True]


def test_gripper_change_alone_is_not_stationary():
    pose = np.zeros((3, 6))
    trajectory = Trajectory(pose, [0.0, 0.5, 0.5], np.arange(3.0))
    assert stationary_mask(trajectory, 1e-4).tolist() == [False, False, True]


def test_over_long_trajectories_are_dropped_after_stationary_removal():
    long = moving(602)  # 601 actions
    result = select(long, Preprocessing())
    assert result.dropped == "more than 600 actions" and len(result.steps) == 0
    # 601 moving states plus a stationary run: 600 actions once the run is gone, so it is kept.
    held = with_holds(moving(601), {100: 50})
    kept = select(held, Preprocessing())
    assert kept.dropped is None and kept.stationary_removed == 50
    assert select(long, Preprocessing(max_actions=None)).dropped is None
    still = Trajectory(np.zeros((5, 6)), np.zeros(5), np.arange(5.0))
    assert select(still, Preprocessing()).dropped == "no motion"


def test_downsampling_to_100_actions():
    trajectory = moving(451)
    result = select(trajectory, Preprocessing())
    assert len(result.steps) == len(result.actions) == 100
    assert result.steps[0] == 0 and result.downsampled_away == 451 - 101
    states = np.concatenate([result.steps, [450]])  # the last state is the last target
    np.testing.assert_allclose(result.actions, delta_actions(trajectory, states), atol=1e-6)
    short = select(moving(40), Preprocessing())
    assert len(short.steps) == 39 and short.downsampled_away == 0


@settings(max_examples=50, deadline=None)
@given(st.integers(2, 700), st.integers(1, 200))
def test_uniform_indices(n, k):
    idx = uniform_indices(n, k)
    assert len(idx) == min(n, k) and idx[0] == 0 and (idx[-1] == n - 1 or k == 1)
    assert (np.diff(idx) > 0).all()
    gaps = np.diff(idx)
    assert len(gaps) == 0 or gaps.max() - gaps.min() <= 1


def test_actions_reach_the_target_state():
    trajectory = moving(20, seed=3)
    actions = delta_actions(trajectory, np.arange(20))
    pose = trajectory.ee_pose
    np.testing.assert_allclose(pose[:-1, :3] + actions[:, :3], pose[1:, :3], atol=1e-6)
    reached = Rotation.from_euler("xyz", actions[:, 3:6]) * Rotation.from_euler(
        "xyz", pose[:-1, 3:]
    )
    target = Rotation.from_euler("xyz", pose[1:, 3:])
    assert (reached.inv() * target).magnitude().max() < 1e-5
    np.testing.assert_allclose(actions[:, 6], trajectory.gripper[1:], atol=1e-6)


def test_bad_trajectories_and_options():
    with pytest.raises(ValueError, match="ee_pose"):
        Trajectory(np.zeros((4, 7)), np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match="gripper"):
        Trajectory(np.zeros((4, 6)), np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        Trajectory(np.full((2, 6), np.nan), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="downsample_to"):
        Preprocessing(downsample_to=0)
    with pytest.raises(ValueError, match="no steps"):
        Trajectory(np.zeros((0, 6)), np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="timestamps"):
        Trajectory(np.zeros((2, 6)), np.zeros(2), np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="stationary_tolerance"):
        Preprocessing(stationary_tolerance=float("nan"))
    with pytest.raises(ValueError, match="image_size"):
        Preprocessing(image_size=(0, -5))
