"""Pretraining trajectories in the paper's form (section 4.2, "Data process").

A recorded trajectory (DROID, or any RGB-only release of it) is a sequence of end-effector states
at the recording's rate. The paper's rules, each an option of ``Preprocessing``:

1. stationary frames removed: a frame whose proprioception (end-effector pose and gripper) equals
   the previous frame's within ``stationary_tolerance`` is dropped;
2. trajectories with more than ``max_actions`` actions (counted after rule 1) dropped;
3. each trajectory uniformly downsampled to ``downsample_to`` actions (shorter ones kept whole);
4. the action at a kept step is the difference between the end-effector's current state and its
   target state, the state at the next kept step: translation in metres and rotation as extrinsic
   xyz Euler angles of ``R_target R_current^T`` (radians), both in the robot base frame, and the
   target gripper position (0 open, 1 closed).

The last kept state has no target, so n kept states give n - 1 (observation, action) pairs; rule 3
keeps ``downsample_to + 1`` states for exactly ``downsample_to`` actions. The x15 / x5 scaling of
translation and rotation is the ``droid_scale`` action normalisation, applied at training time
(``fourdvla.normalize``), so the store keeps metres and radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.observation import ACTION_DIM

PAPER_IMAGE_SIZE = (252, 448)  # (height, width): "RGB-D frames are resized to 448 x 252"


@dataclass
class Trajectory:
    """One recorded trajectory, T steps at the recording's rate.

    Attributes:
        ee_pose: (T, 6) end-effector pose in the robot base frame: position (m) then extrinsic
            xyz Euler angles (rad), DROID's ``cartesian_position``.
        gripper: (T,) gripper position, 0 open .. 1 closed.
        timestamps: (T,) seconds from the start.
    """

    ee_pose: np.ndarray
    gripper: np.ndarray
    timestamps: np.ndarray

    def __post_init__(self):
        self.ee_pose = np.asarray(self.ee_pose, dtype=np.float64)
        self.gripper = np.asarray(self.gripper, dtype=np.float64).reshape(-1)
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        steps = len(self.ee_pose)
        if self.ee_pose.ndim != 2 or self.ee_pose.shape[1] != 6:
            raise ValueError(f"ee_pose: must be (T, 6), got {self.ee_pose.shape}")
        if len(self.gripper) != steps or len(self.timestamps) != steps:
            raise ValueError(
                f"gripper ({len(self.gripper)}) and timestamps ({len(self.timestamps)}) must "
                f"have the {steps} steps of ee_pose"
            )
        if steps == 0:
            raise ValueError("ee_pose: the trajectory has no steps")
        if not (np.isfinite(self.ee_pose).all() and np.isfinite(self.gripper).all()):
            raise ValueError("ee_pose and gripper must be finite")
        if self.timestamps.ndim != 1 or not np.isfinite(self.timestamps).all():
            raise ValueError("timestamps: must be (T,) finite seconds")

    def __len__(self) -> int:
        return len(self.ee_pose)


@dataclass(frozen=True)
class Preprocessing:
    """The paper's preprocessing; None (or False) turns a rule off.

    Attributes:
        image_size: (height, width) every frame is resized to, K scaled with it.
        remove_stationary: rule 1; stationary_tolerance: metres and radians (and gripper units)
            under which two consecutive states count as unchanged.
        max_actions: rule 2, counted after rule 1.
        downsample_to: rule 3, the number of actions kept.
    """

    image_size: tuple[int, int] | None = PAPER_IMAGE_SIZE
    remove_stationary: bool = True
    stationary_tolerance: float = 1e-4
    max_actions: int | None = 600
    downsample_to: int | None = 100

    def __post_init__(self):
        if self.max_actions is not None and self.max_actions < 1:
            raise ValueError(f"max_actions: must be at least 1, got {self.max_actions}")
        if self.downsample_to is not None and self.downsample_to < 1:
            raise ValueError(f"downsample_to: must be at least 1, got {self.downsample_to}")
        if not self.stationary_tolerance >= 0:  # also refuses NaN
            raise ValueError(f"stationary_tolerance: must be >= 0, got {self.stationary_tolerance}")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 1):
            raise ValueError(f"image_size: must be (height, width) > 0, got {self.image_size}")


@dataclass
class Selection:
    """What the rules keep of one trajectory.

    Attributes:
        steps: (n,) indices into the recording of the kept observations (one per action).
        actions: (n, 7) float32 ``[dx, dy, dz, droll, dpitch, dyaw, gripper]`` (m, rad; base frame).
        stationary_removed: frames rule 1 removed; downsampled_away: frames rule 3 removed.
        dropped: why rule 2 dropped the whole trajectory (then steps is empty), else None.
    """

    steps: np.ndarray
    actions: np.ndarray
    stationary_removed: int
    downsampled_away: int
    dropped: str | None = None


def stationary_mask(trajectory: Trajectory, tolerance: float) -> np.ndarray:
    """(T,) True where the state equals the previous frame's within ``tolerance``; frame 0 is
    never stationary."""
    pose = trajectory.ee_pose
    step = np.abs(np.diff(pose[:, :3], axis=0)).max(axis=1)
    # Euler angles wrap at +-pi: compare rotations, not their three numbers.
    rotations = Rotation.from_euler("xyz", pose[:, 3:])
    turn = (rotations[1:] * rotations[:-1].inv()).magnitude()
    grip = np.abs(np.diff(trajectory.gripper))
    still = (step <= tolerance) & (turn <= tolerance) & (grip <= tolerance)
    return np.concatenate([[False], still])


def uniform_indices(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over 0..n-1, both ends included (all n when k >= n)."""
    if k >= n:
        return np.arange(n)
    return np.round(np.linspace(0, n - 1, k)).astype(np.int64)


def delta_actions(trajectory: Trajectory, states: np.ndarray) -> np.ndarray:
    """Actions from each of ``states`` (indices) to the next: (len(states) - 1, 7) float32."""
    pose = trajectory.ee_pose[states]
    rotations = Rotation.from_euler("xyz", pose[:, 3:])
    translation = pose[1:, :3] - pose[:-1, :3]
    rotation = (rotations[1:] * rotations[:-1].inv()).as_euler("xyz")
    gripper = trajectory.gripper[states[1:], None]
    return np.concatenate([translation, rotation, gripper], axis=1).astype(np.float32)


def select(trajectory: Trajectory, config: Preprocessing) -> Selection:
    """Apply rules 1-4 to one trajectory."""
    kept = np.arange(len(trajectory))
    stationary = 0
    if config.remove_stationary:
        moving = ~stationary_mask(trajectory, config.stationary_tolerance)
        stationary = int((~moving).sum())
        kept = kept[moving]
    actions = len(kept) - 1
    if actions < 1:
        return Selection(
            kept[:0], np.zeros((0, ACTION_DIM), np.float32), stationary, 0, "no motion"
        )
    if config.max_actions is not None and actions > config.max_actions:
        reason = f"more than {config.max_actions} actions"
        return Selection(kept[:0], np.zeros((0, ACTION_DIM), np.float32), stationary, 0, reason)
    states = kept
    if config.downsample_to is not None:
        states = kept[uniform_indices(len(kept), config.downsample_to + 1)]
    return Selection(
        steps=states[:-1],
        actions=delta_actions(trajectory, states),
        stationary_removed=stationary,
        downsampled_away=len(kept) - len(states),
    )
