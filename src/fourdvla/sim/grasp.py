"""Grasp planning for the scripted pick-and-place expert (``fourdvla.sim.expert``, whose
conventions hold here: metres, radians, the MuJoCo world frame, the grip site as the tool point).

The grasp is planned from the scene's collision geometry at ``reset``: every candidate
grasp is checked for clearance between the open gripper and all other geoms, for the
robot's reach at the grasp and over the place target, and for the wrist joint's range;
see :meth:`GraspPlanner._choose_grasp`. The lift is checked the same way and, when
the object sits under an overhang (a drawer), preceded by a short horizontal slide. A
grasp that slips, or a descent that lands on something, makes the expert plan again with a
different grasp.

Two grasp styles are supported:

* ``"rim"``: pinch one wall segment of a hollow object (a bowl's side is a ring of
  thin collision boxes), fingers along the segment's normal, ``grasp_depth`` below
  the object's top.
* ``"center"``: close the fingers around the middle of a small object, from above,
  across the narrower horizontal extent of the object.
"""

from __future__ import annotations

import numpy as np

from fourdvla.sim.collision import (
    body_id,
    box_distance,
    boxes,
    collision_points,
    descendants,
    geom_world_points,
)

# Grasp-planning penalty per metre of tool reach beyond the hint's ``reach_soft``.
REACH_PENALTY = 0.5

# Collision boxes thinner than this count as wall segments for a rim grasp, metres.
WALL_THICKNESS = 0.004

# Grasp-planning penalties per radian of pads-to-wall misalignment, metres, and per metre of
# grasp-point inset from a wall.
ALIGN_PENALTY = 0.005
INSET_PENALTY = 0.5

# Grasp-planning penalty per radian of hand yaw needed to reach the grasp orientation, metres.
TURN_PENALTY = 0.003

# Keep the last arm joint this far from its limits when turning the hand, radians.
WRIST_MARGIN = 0.3

# Lowest tool height above the object's bottom for a center grasp, metres (the fingertips
# reach ~1 cm below the tool point).
CENTER_MIN_HEIGHT = 0.012

# Smallest gripper and held-object clearance to other geoms accepted on the way up, metres
# (checked at the points' positions every SWEEP_STEP metres along the way, so it must exceed
# SWEEP_STEP / 2 for thin obstacles not to slip between checks), and the horizontal shifts tried
# to slide an object out from under an overhang first, metres.
LIFT_CLEARANCE = 0.008
SWEEP_STEP = 0.005
EXTRACT_SHIFTS = (0.0, 0.015, 0.03, 0.045)

DEFAULT_HINT = {
    # Grasp style, "rim" or "center".
    "grasp": "rim",
    # Gripper-to-obstacle clearance a grasp candidate needs, and above which candidates count as
    # equally good, metres.
    "clearance_min": 0.006,
    "clearance_ok": 0.015,
    # Distances the rim grasp point may be moved inward from the wall's mid-plane, metres.
    "grasp_insets": (0.0, 0.004, 0.008, 0.012, 0.016),
    # Depth of the grasp point below the top of the object, metres.
    "grasp_depth": 0.012,
    # Height of the tool point above the grasp point at the end of the approach, metres.
    "approach_clearance": 0.06,
    # Horizontal distances from the robot base beyond and within which tool positions are
    # penalised, metres (the arm stalls near full extension, ~0.78 m at carry height, and
    # drifts when folded close to its base).
    "reach_soft": 0.70,
    "reach_min": 0.42,
    # Tool positions farther than this from the robot base make a grasp infeasible, metres.
    "reach_max": 0.77,
    # How much closer to the robot than the place body's centre the object may be put, when
    # that keeps the tool within ``reach_soft``, metres (LIBERO's "on" allows 3 cm).
    "place_slack": 0.01,
    # Minimum clearance of the held object's bottom above where it was picked, and above
    # the top of the place body, while carrying, metres.
    "lift_clearance": 0.06,
    "carry_clearance": 0.06,
    # Height of the held object's bottom above the top of the place body when released, metres.
    "release_height": 0.01,
    # Horizontal offset of the released object's centre from the place body's centre, metres
    # (world frame).
    "place_offset": (0.0, 0.0),
    # Maximum position action while carrying the object (lower = less swinging).
    "carry_speed": 0.8,
}


def wrap(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def grasp_rotation(finger_axis: np.ndarray) -> np.ndarray:
    """Grip-site orientation pointing straight down with the given horizontal finger axis.

    Columns are the site's x (finger axis), y and z (approach direction, world -z) axes.
    """
    x = np.array([finger_axis[0], finger_axis[1], 0.0]) / np.linalg.norm(finger_axis[:2])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


class GraspPlanner:
    """Reads the scene at ``reset`` and plans the grasp (``_grasp_local``, ``_grasp_rot``), where
    the object goes (``_place_xy``) and the lift out (``_plan_lift``).

    Args:
        pick_body: LIBERO object name (key of ``env.obj_body_id``) or MuJoCo body name of the
            object to pick.
        place_body: name of the object to place it on, or of an object's region site (a key of
            ``env.object_sites_dict``, e.g. ``basket_1_contain_region``) to place it in; the object
            is released above the region's centre, clear of its parent object's top.
        task_hint: overrides for :data:`DEFAULT_HINT` (grasp style and side, heights, speeds).

    ``_hang``, the tool's height above the held object's bottom, is measured when the fingers
    close (by the expert) and read by ``_carry_z``.
    """

    def __init__(self, pick_body: str, place_body: str, task_hint: dict | None = None):
        self.pick_body = pick_body
        self.place_body = place_body
        self.hint = {**DEFAULT_HINT, **(task_hint or {})}

    # ------------------------------------------------------------------ state reading
    def _tool_pos(self, env) -> np.ndarray:
        """Grip-site position (3,), metres, world frame."""
        return env.sim.data.site_xpos[self._site].copy()

    def _tool_rot(self, env) -> np.ndarray:
        """Grip-site orientation (3, 3), world frame."""
        return env.sim.data.site_xmat[self._site].reshape(3, 3).copy()

    def _to_world(self, env, local: np.ndarray) -> np.ndarray:
        """A point (3,) given in the pick body's frame, in the world frame."""
        data = env.sim.data
        return data.body_xpos[self._pick] + data.body_xmat[self._pick].reshape(3, 3) @ local

    def _object_origin(self, env) -> np.ndarray:
        """Pick body's origin (3,), world frame: the point LIBERO's "on" / "in" goals test."""
        return env.sim.data.body_xpos[self._pick].copy()

    def _base_xy(self, env) -> np.ndarray:
        """Robot base position in the horizontal plane (2,)."""
        model = env.sim.model
        return env.sim.data.body_xpos[model.body_name2id(env.robots[0].robot_model.root_body)][
            :2
        ].copy()

    def _place_xy(self, env) -> np.ndarray:
        """Where the held object's centre should go (2,).

        The place body's origin plus the hint's ``place_offset`` and the shift toward the robot
        chosen with the grasp (``self._place_shift``, zero until then).
        """
        offset = np.asarray(self.hint["place_offset"]) + self._place_shift
        if self._place_site is not None:
            return env.sim.data.site_xpos[self._place_site][:2] + offset
        return env.sim.data.body_xpos[self._place][:2] + offset

    def reset(self, env) -> None:
        """Read the scene (after the settle steps, gripper open) and plan the grasp."""
        robot = env.robots[0]
        self._site = robot.eef_site_id
        self._pick = body_id(env, self.pick_body)
        self._pick_bodies = set(descendants(env.sim.model, self._pick))
        sites = getattr(env, "object_sites_dict", {})
        if self.place_body in sites:  # a region of an object, e.g. a basket's inside
            self._place_site = env.sim.model.site_name2id(self.place_body)
            self._place = body_id(env, sites[self.place_body].parent_name)
        else:
            self._place_site = None
            self._place = body_id(env, self.place_body)
        self._finger_geoms = {
            side: {env.sim.model.geom_name2id(name) for name in robot.gripper.important_geoms[side]}
            for side in ("left_finger", "right_finger")
        }
        self._gripper = self._gripper_points(env)  # open: reset comes after the open-gripper wait
        self._place_top = float(collision_points(env, self._place)[:, 2].max())
        self._place_shift = np.zeros(2)
        self._failed_grasps: list[tuple[np.ndarray, np.ndarray]] = []
        self._plan(env)

    def _plan(self, env) -> None:
        """Measure the pick body where it is now and choose the grasp."""
        pts = collision_points(env, self._pick)
        data = env.sim.data
        pos, rot = data.body_xpos[self._pick], data.body_xmat[self._pick].reshape(3, 3)
        local = (pts - pos) @ rot
        self._mid_local = (local.min(0) + local.max(0)) / 2
        self._top_local = float(local[:, 2].max())
        self._pick_bottom = float(pts[:, 2].min())
        self._choose_grasp(env, pts)

    def _gripper_points(self, env) -> np.ndarray:
        """Points (M, 3) spanning the gripper's collision geoms as they are now, grip-site frame.

        Mesh vertices and box corners: as the geoms are convex, their distance to an obstacle box
        is close to the smallest distance of these points to it. Covers the fingers, the hand and
        the wrist link that carries them (the bodies rigidly attached to the grip site).
        """
        model, data = env.sim.model, env.sim.data
        root = model.body_name2id(env.robots[0].gripper.root_body)
        bodies = descendants(model, root)
        parent = model.body_parentid[root]
        while True:  # rigid ancestors up to and including the first one with a joint
            bodies.append(parent)
            if model.body_jntnum[parent] > 0:
                break
            parent = model.body_parentid[parent]
        pos, rot = self._tool_pos(env), self._tool_rot(env)
        points = [
            (geom_world_points(model, data, g) - pos) @ rot
            for g in range(model.ngeom)
            if model.geom_bodyid[g] in bodies
            and (model.geom_contype[g] or model.geom_conaffinity[g])
        ]
        return np.concatenate(points)

    def _obstacles(self, env, near: np.ndarray, radius: float):
        """Boxes of the collision geoms within ``radius`` (horizontally) of point ``near``.

        The robot's and the pick body's own geoms are left out.
        """
        model, data = env.sim.model, env.sim.data
        robot_root = model.body_name2id(env.robots[0].robot_model.root_body)
        ignore = set(descendants(model, robot_root)) | set(descendants(model, self._pick))
        geoms = [
            g
            for g in range(model.ngeom)
            if (model.geom_contype[g] or model.geom_conaffinity[g])
            and model.geom_bodyid[g] not in ignore
            and np.linalg.norm(data.geom_xpos[g][:2] - near[:2]) < radius + model.geom_rbound[g]
        ]
        return boxes(env, geoms)

    def _wrist_margin(self, env, turn: float, tool_xy: list[np.ndarray]) -> float:
        """Predicted distance of the last arm joint from its limits, radians.

        With the hand pointing down, its yaw is about (first joint - last joint) plus a constant,
        and the first joint follows the tool's azimuth around the robot base. Turning the hand by
        ``turn`` and moving the tool to each of ``tool_xy`` (world xy) therefore moves the last
        joint by about ``azimuth change - turn``. Returns the smallest margin over ``tool_xy``.
        """
        model, data = env.sim.model, env.sim.data
        robot = env.robots[0]
        q = data.qpos[robot._ref_joint_pos_indexes[-1]]
        lo, hi = model.jnt_range[robot._ref_joint_indexes[-1]]
        base = self._base_xy(env)

        def azimuth(xy):
            return np.arctan2(xy[1] - base[1], xy[0] - base[0])

        now = azimuth(self._tool_pos(env)[:2])
        predicted = [q - turn + wrap(azimuth(xy) - now) for xy in tool_xy]
        return min(min(p - lo, hi - p) for p in predicted)

    def _reachable_yaw(
        self, env, finger: float, current: float, tool_xy: list[np.ndarray]
    ) -> float:
        """Finger-axis angle equivalent to ``finger`` (it may be flipped by pi) to turn the hand to.

        The gripper is symmetric, so both angles grasp the same way: prefer the smaller turn unless
        it would bring the last arm joint within ``WRIST_MARGIN`` of a limit at the grasp or the
        place pose (``tool_xy``).
        """
        options = []
        for angle in (finger, finger + np.pi):
            turn = wrap(angle - current)
            margin = self._wrist_margin(env, turn, tool_xy)
            options.append((margin < WRIST_MARGIN, abs(turn), wrap(angle)))
        return min(options)[2]

    def _wall_grasps(self, env) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        """Rim grasp candidates: one per wall segment of the pick body.

        A wall segment is a collision box thinner than ``WALL_THICKNESS`` whose thin axis (the
        wall's normal) is within 45 degrees of horizontal, like the boxes that make up a bowl's
        side. Its grasp point is on the box's mid-plane, ``grasp_depth`` below the body's top (but
        inside the box), so the pads close on the two faces of the segment; the finger axis is the
        horizontal direction of the normal (the hand stays vertical, so on a sloping wall the pads
        meet it at the slope angle, the misalignment). Each segment gives one candidate per hint
        ``grasp_insets`` value, the grasp point moved inward from the wall by it: the outer finger
        then needs less room, and closing pushes the object away from the outer finger by about
        the inset. Returns
        (grasp point in the body frame, finger axis in the world frame, misalignment in radians,
        inset in metres) tuples.
        """
        model, data = env.sim.model, env.sim.data
        body_rot = data.body_xmat[self._pick].reshape(3, 3)
        body_pos = data.body_xpos[self._pick]
        candidates = []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != self._pick or model.geom_type[g] != 6:
                continue
            size = model.geom_size[g]
            rot = body_rot.T @ data.geom_xmat[g].reshape(3, 3)  # box axes in the body frame
            centre = body_rot.T @ (data.geom_xpos[g] - body_pos)
            thin = int(np.argmin(size))
            normal = rot[:, thin]
            if size[thin] > WALL_THICKNESS / 2 or abs(normal[2]) > np.sqrt(0.5):
                continue
            up = max((i for i in range(3) if i != thin), key=lambda i: abs(rot[2, i]))
            axis = rot[:, up] * np.sign(rot[2, up])
            along = (self._top_local - self.hint["grasp_depth"] - centre[2]) / axis[2]
            point = centre + np.clip(along, -size[up], size[up]) * axis
            outward = np.sign(normal[:2] @ (centre[:2] - self._mid_local[:2])) * normal
            world_normal = body_rot @ outward
            level = np.array([world_normal[0], world_normal[1], 0.0]) / np.linalg.norm(
                world_normal[:2]
            )
            slope = float(np.arccos(np.clip(level @ world_normal, -1.0, 1.0)))
            inward = -np.array([outward[0], outward[1], 0.0]) / np.linalg.norm(outward[:2])
            for inset in self.hint["grasp_insets"]:
                candidates.append((point + inset * inward, level, slope, inset))
        if not candidates:
            raise ValueError(f"{self.pick_body} has no wall segments for a rim grasp")
        return candidates

    def _center_grasps(
        self, env, pts: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
        """Center grasp candidates for an object with collision points ``pts`` (N, 3), world frame.

        The grasp point is above the middle of the object's horizontal footprint, ``grasp_depth``
        below its top (but at least ``CENTER_MIN_HEIGHT`` above its bottom); the fingers close
        across the footprint's narrow principal axis, or up to 40 degrees off it. Same tuples as
        :meth:`_wall_grasps` (misalignment and inset zero).
        """
        data = env.sim.data
        pos, rot = data.body_xpos[self._pick], data.body_xmat[self._pick].reshape(3, 3)
        xy = pts[:, :2]
        mid = (xy.min(0) + xy.max(0)) / 2
        _, vectors = np.linalg.eigh(np.cov((xy - mid).T))
        narrow = np.arctan2(vectors[1, 0], vectors[0, 0])  # eigenvector of the smaller eigenvalue
        z = max(pts[:, 2].max() - self.hint["grasp_depth"], pts[:, 2].min() + CENTER_MIN_HEIGHT)
        grasp_local = rot.T @ (np.array([mid[0], mid[1], z]) - pos)
        return [
            (grasp_local, np.array([np.cos(narrow + d), np.sin(narrow + d), 0.0]), 0.0, 0.0)
            for d in np.radians([0, -20, 20, -40, 40])
        ]

    def _choose_grasp(self, env, pts: np.ndarray) -> None:
        """Choose the grasp point (``self._grasp_local``, pick-body frame) and tool orientation.

        ``pts`` (N, 3) are the pick body's collision points (world frame). Each candidate (a wall
        segment for a rim grasp, a finger yaw for a centre grasp) is scored by the clearance
        between the open gripper and every other collision geom at the grasp pose and at heights
        up to ``approach_clearance`` above it. Candidates are feasible with more than
        ``clearance_min`` of clearance, no tool position beyond ``reach_max`` from the robot base,
        and if they have not failed before in this episode. The score is the clearance capped at
        ``clearance_ok``, minus ``REACH_PENALTY`` times how far the tool positions at the grasp
        and over the place body go beyond ``reach_soft`` from the robot base (or within
        ``reach_min`` of it), ``TURN_PENALTY`` times the yaw needed, ``ALIGN_PENALTY`` times the
        pads-to-wall angle and ``INSET_PENALTY`` times the inset. Feasible candidates come
        first, then the higher score, then the smaller yaw. Sets ``self._grasp_rot`` (the tool
        orientation, world frame), ``self._place_shift`` and ``self.grasp_clearance``.
        """
        h = self.hint
        current = np.arctan2(self._tool_rot(env)[1, 0], self._tool_rot(env)[0, 0])
        candidates = (
            self._wall_grasps(env) if h["grasp"] == "rim" else self._center_grasps(env, pts)
        )
        extent = pts[:, :2].max(0) - pts[:, :2].min(0)
        radius = np.linalg.norm(self._gripper[:, :2], axis=1).max() + np.linalg.norm(extent) / 2
        centre = self._object_origin(env)
        boxes = self._obstacles(env, (pts.min(0) + pts.max(0)) / 2, radius)
        heights = np.linspace(0.0, h["approach_clearance"], 4)
        base = self._base_xy(env)
        best = None
        for grasp_local, axis, misalignment, inset in candidates:
            grasp = self._to_world(env, grasp_local)
            # Over the place body the tool keeps its offset from the object; if that is far from
            # the robot, aim the object up to ``place_slack`` closer to the robot.
            place_tool = self._place_xy(env) - self._place_shift + grasp[:2] - centre[:2]
            distance = np.linalg.norm(place_tool - base)
            shift = (
                (base - place_tool)
                / distance
                * min(h["place_slack"], max(distance - h["reach_soft"], 0.0))
            )
            tool_xy = [grasp[:2], place_tool + shift]
            yaw = np.arctan2(axis[1], axis[0])
            finger = self._reachable_yaw(env, yaw, current, tool_xy)
            tool_rot = grasp_rotation(axis if abs(wrap(finger - yaw)) < 1.0 else -axis)
            points = self._gripper @ tool_rot.T + grasp
            column = (points[None] + heights[:, None, None] * [0.0, 0.0, 1.0]).reshape(-1, 3)
            clearance = box_distance(column, boxes).min()
            reach = [np.linalg.norm(xy - base) for xy in tool_xy]
            overreach = max(max(reach) - h["reach_soft"], h["reach_min"] - min(reach), 0.0)
            turn = abs(wrap(finger - current))
            score = (
                min(clearance, h["clearance_ok"])
                - REACH_PENALTY * overreach
                - TURN_PENALTY * turn
                - ALIGN_PENALTY * misalignment
                - INSET_PENALTY * inset
            )
            failed_before = any(
                np.linalg.norm(grasp_local - p) < 0.01 and abs(axis @ a) > np.cos(0.2)
                for p, a in self._failed_grasps
            )
            feasible = (
                clearance > h["clearance_min"] and max(reach) < h["reach_max"] and not failed_before
            )
            key = (feasible, round(score, 4), -turn)
            if best is None or key > best[0]:
                best = (key, grasp_local, axis, tool_rot, clearance, shift)
        (
            _,
            self._grasp_local,
            self._grasp_axis,
            self._grasp_rot,
            self.grasp_clearance,
            self._place_shift,
        ) = best

    def _plan_lift(self, env) -> list[np.ndarray]:
        """Tool waypoints (each (3,), world frame) that take the grasped object up to carry height.

        A straight lift is used if the held object and the gripper (as they are now) stay
        ``LIFT_CLEARANCE`` clear of every other geom on the way up. Otherwise (the object sits
        under an overhang, e.g. in a drawer) the object is first raised by 5 mm and slid
        horizontally by the shortest shift in ``EXTRACT_SHIFTS`` (metres) and 12 directions after
        which both the slide and the lift are clear; with none clear, the longest-clearance
        candidate is used.
        """
        tool = self._tool_pos(env)
        moving = np.concatenate(
            [
                collision_points(env, self._pick),
                self._gripper_points(env) @ self._tool_rot(env).T + tool,
            ]
        )
        carry_z = self._carry_z()
        reach = np.linalg.norm(moving[:, :2] - tool[:2], axis=1).max() + max(EXTRACT_SHIFTS)
        boxes = self._obstacles(env, tool, reach)
        rise = np.arange(0.005, carry_z - tool[2], SWEEP_STEP)
        best = None
        for shift in EXTRACT_SHIFTS:
            directions = [0.0] if shift == 0.0 else np.radians(np.arange(0, 360, 30))
            for a in directions:
                d = np.array([np.cos(a), np.sin(a), 0.0])
                slide = [
                    d * s + [0.0, 0.0, 0.005] for s in np.arange(0.0, shift + 1e-9, SWEEP_STEP)
                ]
                lift = [d * shift + [0.0, 0.0, z] for z in rise]
                clearance = min(box_distance(moving + delta, boxes).min() for delta in slide + lift)
                if best is None or clearance > best[0]:
                    best = (clearance, d * shift)
            if best[0] > LIFT_CLEARANCE:
                break
        d = best[1]
        if not d.any():
            return [np.array([tool[0], tool[1], carry_z])]
        start = tool + d + [0.0, 0.0, 0.005]
        return [start, np.array([start[0], start[1], carry_z])]

    def _grasp_point(self, env) -> np.ndarray:
        """Where the tool point should be when the fingers close, (3,), world frame."""
        return self._to_world(env, self._grasp_local)

    def _carry_z(self) -> float:
        """Tool height while carrying, metres: the held object's bottom clears both bodies."""
        h = self.hint
        bottom = max(
            self._pick_bottom + h["lift_clearance"], self._place_top + h["carry_clearance"]
        )
        return bottom + self._hang
