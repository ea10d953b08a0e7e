"""The MV-Bench camera rig (paper section 3.5 and its MV-Bench table) on LIBERO's table-top scene.

Views sit on a horizontal circle around the workspace, all looking at one point. The circle is
the default ``agentview`` camera swept around the vertical axis through its aim point, so azimuth
0 *is* agentview: same position, direction and field of view. Azimuth is measured in degrees,
counter-clockwise seen from above (from world +x towards +y). Training views: 0, 60, 120, 270,
300, 330; test views 15 degrees from the nearest training view: 15, 45, 75, 105; 30 degrees: 30,
90.

The numbers below were measured on the libero_spatial scene (``agentview`` at world
(0.6586, 0, 1.6104), looking down 38.9 degrees; its optical axis meets the table top z = 0.90 at
(-0.2210, 0, 0.90)); ``tests/test_sim.py`` checks them against the live scene. All positions are in
the simulator's world frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fourdvla.geometry import project
from fourdvla.sim.env import CameraSpec

TRAIN_AZIMUTHS = (0, 60, 120, 270, 300, 330)
TEST_AZIMUTHS = {15: 15, 45: 15, 75: 15, 105: 15, 30: 30, 90: 30}  # azimuth -> offset to train
WORKSPACE_MARGIN = 0.05  # metres around the movable objects' footprint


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
        return CameraSpec(f"mv_{round(azimuth) % 360:03d}", position, self.look_at, self.fovy)

    def cameras(self, azimuths=None) -> list[CameraSpec]:
        """The views at ``azimuths`` (default: all training and test views)."""
        if azimuths is None:
            azimuths = sorted({*TRAIN_AZIMUTHS, *TEST_AZIMUTHS})
        return [self.camera(a) for a in azimuths]


LIBERO_TABLETOP_RIG = Rig()


def workspace_visibility(env, camera: str, tolerance: float = 0.02, grid: int = 24) -> float:
    """Fraction of the workspace's table top that ``camera`` sees.

    The workspace is the rectangle spanned by the task's movable objects (their body origins,
    plus a 5 cm margin) on the table plane, sampled on a grid. A point is seen when it projects
    inside the image and the rendered depth there is within ``tolerance`` metres of its own depth
    (nothing in between). The objects themselves hide part of it in every view; a view blocked by
    the robot or a fixture such as the cabinet loses much more.
    """
    view = env.camera(camera)
    table_z = env.raw.workspace_offset[2]
    bodies = [env.raw.obj_body_id[name] for name in env.raw.objects_dict]
    xy = env.sim.data.body_xpos[bodies][:, :2]
    low, high = xy.min(axis=0) - WORKSPACE_MARGIN, xy.max(axis=0) + WORKSPACE_MARGIN
    xs, ys = np.meshgrid(np.linspace(low[0], high[0], grid), np.linspace(low[1], high[1], grid))
    world = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, table_z)], axis=1)
    uv, z = project(env.world_to_base(world), view["K"], view["cam_to_base"])
    h, w = view["depth"].shape
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = np.zeros(len(world), dtype=bool)
    rendered = view["depth"][v[inside], u[inside]]
    seen[inside] = np.abs(rendered - z[inside]) < tolerance
    return float(seen.mean())


def contact_sheet(env, path, azimuths=None, axis_length: float = 0.15) -> dict[str, float]:
    """Render every rig view of ``env`` (which must have them as cameras) with the robot base
    axes drawn in (x red, y green, z blue, ``axis_length`` metres), write a PNG to ``path``, and
    return each view's workspace visibility."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    specs = LIBERO_TABLETOP_RIG.cameras(azimuths)
    columns = 4
    rows = -(-len(specs) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 4.3 * rows))
    visibility = {}
    axes_points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]) * axis_length
    for ax, spec in zip(np.ravel(axes), specs, strict=False):
        view = env.camera(spec.name)
        visibility[spec.name] = workspace_visibility(env, spec.name)
        ax.imshow(view["rgb"])
        uv, z = project(axes_points, view["K"], view["cam_to_base"])
        for end, colour in zip((1, 2, 3), ("red", "lime", "blue"), strict=True):
            if z[0] > 0 and z[end] > 0:
                ax.plot(*zip(uv[0], uv[end], strict=True), color=colour, linewidth=2.5)
        azimuth = int(spec.name[3:])
        role = "train" if azimuth in TRAIN_AZIMUTHS else f"test, {TEST_AZIMUTHS[azimuth]} deg off"
        ax.set_title(f"{spec.name}: {role}\nworkspace visible {visibility[spec.name]:.0%}")
        ax.set_xlim(0, view["rgb"].shape[1])
        ax.set_ylim(view["rgb"].shape[0], 0)
        ax.axis("off")
    for ax in np.ravel(axes)[len(specs) :]:
        ax.axis("off")
    fig.suptitle("MV-Bench rig on libero_spatial (robot base axes: x red, y green, z blue)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return visibility
