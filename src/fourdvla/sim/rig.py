"""The MV-Bench rig's views in the live scene: how much of the workspace each sees, a contact
sheet of them all and the report of ``fourdvla sim rig``. The rig itself is plain data in
``fourdvla.sim.cameras``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fourdvla.geometry import project
from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG, TEST_AZIMUTHS, TRAIN_AZIMUTHS, Rig
from fourdvla.sim.env import rig_env

WORKSPACE_MARGIN = 0.05  # metres around the movable objects' footprint


def scene_rig(env, camera: str = "agentview") -> Rig:
    """The rig of a scene, as the MV-Bench rig is built: ``camera`` (the scene's front view)
    swept around the vertical axis through the point where its optical axis meets the work
    surface (the table top, or the floor of a floor scene: LIBERO's ``workspace_offset``). Aim
    point, radius and height in the world frame, metres; the camera's field of view."""
    model = env.sim.model
    cam = model.camera_name2id(camera)
    env.sim.forward()
    position = np.array(env.sim.data.cam_xpos[cam])
    axis = -env.sim.data.cam_xmat[cam].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
    surface = float(env.raw.workspace_offset[2])
    if axis[2] >= 0:
        raise ValueError(f"camera: {camera} does not look down at the work surface")
    aim = position + axis * (surface - position[2]) / axis[2]
    radius = float(np.hypot(*(position[:2] - aim[:2])))
    return Rig(tuple(float(v) for v in aim), radius, float(position[2]), float(model.cam_fovy[cam]))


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
    import matplotlib  # the sim extra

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


def _role(azimuth: int) -> str:
    """MV-Bench role: train, or test with its offset from the nearest training view."""
    return f"test (+{TEST_AZIMUTHS[azimuth]} deg)" if azimuth in TEST_AZIMUTHS else "train"


def rig_report(suite: str, task: int, init_state: int, size: int, path) -> list[dict]:
    """Every rig view of ``suite``'s ``task`` at ``init_state``, rendered at ``size`` x ``size``:
    the contact sheet goes to ``path`` (PNG), and each view's azimuth, role, pose, field of view
    and workspace visibility are returned."""
    azimuths = sorted({*TRAIN_AZIMUTHS, *TEST_AZIMUTHS})
    specs = LIBERO_TABLETOP_RIG.cameras(azimuths)
    env = rig_env(suite, task, cameras=(), rig=azimuths, height=size, width=size, hard_reset=False)
    try:
        env.reset(init_state, render=False)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        visibility = contact_sheet(env, path)
    finally:
        env.close()
    return [
        {
            "name": spec.name,
            "azimuth_deg": azimuth,
            "role": _role(azimuth),
            "position": list(spec.position),
            "target": list(spec.target),
            "fovy_deg": spec.fovy,
            "workspace_visible": visibility[spec.name],
        }
        for spec, azimuth in zip(specs, azimuths, strict=True)
    ]
