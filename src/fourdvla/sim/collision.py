"""Collision geometry of a MuJoCo scene as points and oriented boxes, for the scripted expert's
planning: world frame, metres (``fourdvla.sim.expert``'s conventions). Reads the simulation,
never writes it.
"""

from __future__ import annotations

import numpy as np


def descendants(model, root: int) -> list[int]:
    """Ids of body ``root`` and every body below it in the kinematic tree."""
    ids = [root]
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in ids:
            ids.append(b)
    return ids


def geom_world_points(model, data, g: int) -> np.ndarray:
    """Points (N, 3) in the world frame whose bounding box covers collision geom ``g``."""
    pos = data.geom_xpos[g]
    rot = data.geom_xmat[g].reshape(3, 3)
    size = model.geom_size[g]
    gtype = model.geom_type[g]
    if gtype == 7:  # mesh: its vertices
        adr, num = (
            model.mesh_vertadr[model.geom_dataid[g]],
            model.mesh_vertnum[model.geom_dataid[g]],
        )
        local = model.mesh_vert[adr : adr + num]
    elif gtype == 6:  # box: its corners
        local = (
            np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
        )
    elif gtype == 5:  # cylinder: box around it
        r, h = size[0], size[1]
        local = np.array(
            [[sx * r, sy * r, sz * h] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        )
    elif gtype == 3:  # capsule: box around it
        r, h = size[0], size[1] + size[0]
        local = np.array(
            [[sx * r, sy * r, sz * h] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        )
    else:  # sphere, ellipsoid or anything else: its bounding sphere
        r = model.geom_rbound[g]
        local = np.array(
            [[sx * r, sy * r, sz * r] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        )
    return local @ rot.T + pos


def collision_points(env, body_id: int) -> np.ndarray:
    """World-frame points (N, 3) bounding the collision geoms of a body and its children."""
    model, data = env.sim.model, env.sim.data
    bodies = set(descendants(model, body_id))
    pts = [
        geom_world_points(model, data, g)
        for g in range(model.ngeom)
        if model.geom_bodyid[g] in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]
    return np.concatenate(pts)


def boxes(env, geoms: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented boxes (centres (N, 3), rotations (N, 3, 3), half sizes (N, 3)) covering geoms.

    Box geoms are used as they are; any other geom is replaced by its world-frame bounding box.
    """
    model, data = env.sim.model, env.sim.data
    centres, rots, halves = [], [], []
    for g in geoms:
        if model.geom_type[g] == 6:
            centres.append(data.geom_xpos[g])
            rots.append(data.geom_xmat[g].reshape(3, 3))
            halves.append(model.geom_size[g])
        else:
            pts = geom_world_points(model, data, g)
            centres.append((pts.min(0) + pts.max(0)) / 2)
            rots.append(np.eye(3))
            halves.append((pts.max(0) - pts.min(0)) / 2)
    return np.array(centres), np.array(rots), np.array(halves)


def box_distance(points: np.ndarray, boxes) -> np.ndarray:
    """Distance (M,) from each point (M, 3) to the nearest box; negative inside a box."""
    centres, rots, halves = boxes
    local = np.einsum("nji,mnj->mni", rots, points[:, None, :] - centres[None])  # (M, N, 3)
    excess = np.abs(local) - halves[None]
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
    inside = np.minimum(excess.max(-1), 0.0)
    return (outside + inside).min(1)


def body_id(env, name: str) -> int:
    """MuJoCo body id of a LIBERO object (``env.obj_body_id``) or of a raw body name."""
    if name in getattr(env, "obj_body_id", {}):
        return env.obj_body_id[name]
    return env.sim.model.body_name2id(name)
