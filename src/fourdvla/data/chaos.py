"""Coordinate-system chaos (the paper's appendix): training data whose robot frame is moved at
random, once per (trajectory, viewpoint) pair, as in a pretraining mix where each scene's robot
base sits somewhere else relative to its cameras.

The transform changes the action labels and the camera poses (``cam_to_base``), never the images
or depth; the gripper is unchanged (``fourdvla.geometry.change_robot_frame``). Proprioception
would move with it, but the model does not read it. A model without the spatial embedding sees
the same images with labels in frames it cannot observe; one with it sees the frame in its 3D
points.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.geometry import change_robot_frame


@dataclass(frozen=True)
class FrameChaos:
    """Random robot frames, one per (episode, camera) pair, reproducible from ``seed``.

    Attributes:
        rotation_deg: the frame turns about the base z axis by an angle drawn uniformly in
            [-rotation_deg, rotation_deg] degrees (the paper's levels: 0, 15, 30, 90).
        translation_m: and moves by a vector whose coordinates are drawn uniformly in
            [-translation_m, translation_m] metres (the paper: "within a range of 0.5").
        seed: the draws for a pair depend on the seed and the pair's names alone, so every
            process, epoch and model arm trained with one seed sees the same frames.
    """

    rotation_deg: float = 0.0
    translation_m: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.rotation_deg <= 180.0:
            raise ValueError(f"rotation_deg: must be in [0, 180], got {self.rotation_deg}")
        if self.translation_m < 0:
            raise ValueError(f"translation_m: must be >= 0, got {self.translation_m}")

    def frame(self, episode: str, camera: str) -> tuple[Rotation, np.ndarray]:
        """The pair's frame change: rotation q and translation t (metres), p -> q p + t."""
        # crc32, not hash(): Python salts str hashes per process.
        rng = np.random.default_rng(
            [self.seed, zlib.crc32(episode.encode()), zlib.crc32(camera.encode())]
        )
        angle = rng.uniform(-self.rotation_deg, self.rotation_deg)
        t = rng.uniform(-self.translation_m, self.translation_m, 3)
        return Rotation.from_euler("z", angle, degrees=True), t

    def actions(self, episode: str, camera: str, actions, action_rotation: str) -> np.ndarray:
        """(T, 7) actions in the pair's frame; ``action_rotation`` is the data's parametrisation."""
        q, t = self.frame(episode, camera)
        moved = change_robot_frame(q, t, action=actions, action_rotation=action_rotation)
        return moved.action.astype(np.float32)

    def camera(self, episode: str, camera: str, view: dict) -> dict:
        """One camera's frame (the contract's dict) with ``cam_to_base`` in the pair's frame."""
        q, t = self.frame(episode, camera)
        pose = np.asarray(view["cam_to_base"])
        moved = change_robot_frame(q, t, cam_to_base=pose).cam_to_base
        return {**view, "cam_to_base": moved.astype(pose.dtype)}
