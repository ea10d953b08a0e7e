"""Synthetic calibrated RGB-D episodes: a ray-cast table-top scene, exact by construction.

Used by the smoke run and the tests where the simulator is not needed: depth, K and cam_to_base
are consistent to float precision, so geometry can be checked against known surfaces. The scene
lives in the robot base frame (metres): a table plane z = ``table_height``, a few boxes, and a
"gripper" box that moves along a straight path, seen by a fixed front camera and by a wrist camera
that rides on the gripper looking down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fourdvla.geometry import intrinsics_from_fov, look_at, pixel_centres


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre and full size in metres (base frame), RGB colour."""

    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    colour: tuple[int, int, int]


@dataclass(frozen=True)
class SyntheticScene:
    """A table plane with boxes; a pixel whose ray hits nothing within ``far`` m has no depth."""

    boxes: tuple[Box, ...] = (
        Box((0.55, 0.10, 0.04), (0.08, 0.08, 0.08), (200, 40, 40)),
        Box((0.50, -0.15, 0.025), (0.12, 0.06, 0.05), (40, 160, 60)),
    )
    table_height: float = 0.0
    far: float = 3.0

    def render(self, K, cam_to_base, height: int, width: int, extra: tuple[Box, ...] = ()):
        """Ray-cast the scene. Returns rgb (H, W, 3) uint8 and depth (H, W) float32 metric
        z-depth in metres (0 = missing)."""
        K = np.asarray(K, dtype=np.float64)
        pose = np.asarray(cam_to_base, dtype=np.float64)
        rays_cam = pixel_centres(height, width).numpy().astype(np.float64) @ np.linalg.inv(K).T
        rays = rays_cam @ pose[:3, :3].T  # base-frame directions with unit camera z
        origin = pose[:3, 3]
        best = np.full((height, width), np.inf)
        rgb = np.zeros((height, width, 3), dtype=np.uint8)
        rgb[:] = (30, 30, 45)  # background

        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (self.table_height - origin[2]) / rays[..., 2]
        hit = np.isfinite(lam) & (lam > 0)
        points = origin + lam[..., None] * rays
        checker = (np.floor(points[..., 0] / 0.05) + np.floor(points[..., 1] / 0.05)) % 2
        table = np.where(checker[..., None] > 0, (170, 150, 120), (120, 100, 80)).astype(np.uint8)
        best = np.where(hit, lam, best)
        rgb = np.where(hit[..., None], table, rgb)

        for box in self.boxes + tuple(extra):
            low = np.asarray(box.centre) - np.asarray(box.size) / 2
            high = np.asarray(box.centre) + np.asarray(box.size) / 2
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (low - origin) / rays
                t2 = (high - origin) / rays
            near = np.nanmax(np.minimum(t1, t2), axis=-1)
            far = np.nanmin(np.maximum(t1, t2), axis=-1)
            hit = (near <= far) & (near > 0) & (near < best)
            best = np.where(hit, near, best)
            rgb = np.where(hit[..., None], np.asarray(box.colour, dtype=np.uint8), rgb)

        depth = np.where(best <= self.far, best, 0.0).astype(np.float32)
        return rgb, depth


def synthetic_episode(
    steps: int = 12,
    size: tuple[int, int] = (240, 320),
    views: tuple[str, ...] = ("agentview", "wrist"),
    instruction: str = "pick up the red cube and place it on the green block",
    scene: SyntheticScene | None = None,
) -> list[dict]:
    """A list of contract observations of the gripper moving from above the table to the cube.

    ``agentview`` is a fixed camera 1 m in front of the workspace and 0.6 m up; ``wrist`` rides
    10 cm above the gripper looking straight down. ``state`` is the gripper position (metres).
    """
    scene = scene or SyntheticScene()
    height, width = size
    start, end = np.array([0.35, -0.2, 0.35]), np.array([0.55, 0.10, 0.12])
    fixed = {
        "agentview": (
            intrinsics_from_fov(height, width, np.deg2rad(50)),
            look_at([1.4, 0.0, 0.6], [0.5, 0.0, 0.05]),
        )
    }
    observations = []
    for i in range(steps):
        gripper = start + (end - start) * i / max(steps - 1, 1)
        gripper_box = Box(tuple(gripper), (0.04, 0.10, 0.04), (90, 90, 220))
        cameras = {}
        for name in views:
            if name == "wrist":
                K = intrinsics_from_fov(height, width, np.deg2rad(75))
                pose = look_at(
                    gripper + np.array([0, 0, 0.10]), gripper - np.array([0, 0, 1.0]), up=(1, 0, 0)
                )
                rgb, depth = scene.render(K, pose, height, width)  # the wrist sees past the gripper
            elif name in fixed:
                K, pose = fixed[name]
                rgb, depth = scene.render(K, pose, height, width, extra=(gripper_box,))
            else:
                raise ValueError(f"views: unknown synthetic camera {name!r}")
            cameras[name] = {"rgb": rgb, "depth": depth, "K": K, "cam_to_base": pose}
        observations.append(
            {"instruction": instruction, "cameras": cameras, "state": gripper.astype(np.float32)}
        )
    return observations
