"""Cameras as plain data: added cameras, LIBERO's default views and the MV-Bench rig.

Nothing here touches the simulator, so any module can import it.

The MV-Bench rig (paper section 3.5 and its MV-Bench table) puts views on a horizontal circle
around LIBERO's table-top workspace, all looking at one point. The circle is the default
``agentview`` camera swept around the vertical axis through its aim point, so azimuth 0 *is*
agentview: same position, direction and field of view. Azimuth is measured in degrees,
counter-clockwise seen from above (from world +x towards +y). Training views: 0, 60, 120, 270,
300, 330; test views 15 degrees from the nearest training view: 15, 45, 75, 105; 30 degrees: 30,
90.

The numbers below were measured on the libero_spatial scene (``agentview`` at world
(0.6586, 0, 1.6104), looking down 38.9 degrees; its optical axis meets the table top z = 0.90 at
(-0.2210, 0, 0.90)); ``tests/test_sim.py`` checks them against the live scene. All positions are in
the simulator's world frame, metres.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.geometry import look_at

DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")
TRAIN_AZIMUTHS = (0, 60, 120, 270, 300, 330)
TEST_AZIMUTHS = {15: 15, 45: 15, 75: 15, 105: 15, 30: 30, 90: 30}  # azimuth -> offset to train


@dataclass(frozen=True)
class CameraSpec:
    """An added camera: position and look-at target in the simulator's world frame (metres),
    vertical field of view in degrees. The image's up direction is world +z."""

    name: str
    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 45.0

    def mujoco_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion w x y z) of the MuJoCo camera: it looks along its -z, y up."""
        cam_to_world = look_at(self.position, self.target)  # OpenCV axes
        rotation = cam_to_world[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        x, y, z, w = Rotation.from_matrix(rotation).as_quat()
        return np.asarray(self.position, dtype=np.float64), np.array([w, x, y, z])


@dataclass(frozen=True)
class Rig:
    """A circle of cameras: aim point, radius (horizontal distance to it) and camera height,
    world frame, metres; vertical field of view in degrees."""

    look_at: tuple[float, float, float] = (-0.2210, 0.0, 0.90)
    radius: float = 0.8796
    height: float = 1.6104
    fovy: float = 45.0

    def camera(self, azimuth: float) -> CameraSpec:
        """The view at ``azimuth`` degrees, named ``mv_<azimuth>`` (e.g. ``mv_015``)."""
        a = np.deg2rad(azimuth)
        cx, cy, _ = self.look_at
        position = (cx + self.radius * np.cos(a), cy + self.radius * np.sin(a), self.height)
        return CameraSpec(view_name(azimuth), position, self.look_at, self.fovy)

    def cameras(self, azimuths: Sequence[float] | None = None) -> list[CameraSpec]:
        """The views at ``azimuths`` (default: all training and test views)."""
        if azimuths is None:
            azimuths = sorted({*TRAIN_AZIMUTHS, *TEST_AZIMUTHS})
        return [self.camera(a) for a in azimuths]


@dataclass(frozen=True)
class RandomViews:
    """Views drawn at random around a scene's rig (``sim.rig.scene_rig``), as a multi-camera
    data set's many set-ups: ``count`` cameras named ``pv_0``, ``pv_1``, ... per episode, each at
    an azimuth drawn uniformly in ``azimuth_deg`` (degrees from the scene's front camera,
    counter-clockwise seen from above), at the rig's radius times a factor in ``radius_scale``
    and its height plus an offset in ``height_offset_m`` (metres), looking at the rig's aim point
    moved by up to ``look_at_jitter_m`` in x and y, with a vertical field of view in
    ``fovy_deg``. The draw is fixed by ``seed`` and the episode's key."""

    count: int = 3
    azimuth_deg: tuple[float, float] = (-135.0, 135.0)
    radius_scale: tuple[float, float] = (0.8, 1.2)
    height_offset_m: tuple[float, float] = (-0.15, 0.15)
    look_at_jitter_m: float = 0.05
    fovy_deg: tuple[float, float] = (40.0, 50.0)
    seed: int = 0

    def __post_init__(self):
        if self.count < 1:
            raise ValueError(f"count: at least one view, got {self.count}")
        for name in ("azimuth_deg", "radius_scale", "height_offset_m", "fovy_deg"):
            low, high = getattr(self, name)
            if low > high:
                raise ValueError(f"{name}: ({low}, {high}) is not a range")

    def names(self) -> tuple[str, ...]:
        return tuple(f"pv_{i}" for i in range(self.count))

    def draw(self, rig: Rig, key: str) -> list[CameraSpec]:
        """The views of the episode ``key`` around ``rig`` (world frame, metres)."""
        digest = hashlib.sha256(f"{self.seed}:{key}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        views = []
        for name in self.names():
            a = np.deg2rad(rng.uniform(*self.azimuth_deg))
            radius = rig.radius * rng.uniform(*self.radius_scale)
            height = rig.height + rng.uniform(*self.height_offset_m)
            jitter = rng.uniform(-self.look_at_jitter_m, self.look_at_jitter_m, 2)
            cx, cy, cz = rig.look_at
            target = (cx + jitter[0], cy + jitter[1], cz)
            position = (cx + radius * np.cos(a), cy + radius * np.sin(a), height)
            views.append(CameraSpec(name, position, target, float(rng.uniform(*self.fovy_deg))))
        return views


def view_name(azimuth: float) -> str:
    """The rig view's camera name, ``mv_<azimuth>`` in three digits (``mv_015``)."""
    return f"mv_{round(azimuth) % 360:03d}"


LIBERO_TABLETOP_RIG = Rig()
