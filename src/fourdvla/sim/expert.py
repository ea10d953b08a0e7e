"""Scripted pick-and-place expert for LIBERO, driven by privileged simulator state.

The expert reads body poses and collision geometry from ``env.sim`` and outputs
LIBERO ``OSC_POSE`` delta actions. It never writes simulator state.

Conventions used throughout this module:

* Lengths are in metres, angles in radians, everything in the MuJoCo world frame
  (x away from the robot base, y to the robot's left, z up; the table top of the
  libero_spatial scenes is at z ~ 0.90, the floor of the libero_object scenes at 0).
* The tool point is the ``gripper0_grip_site`` site (between the finger pads).
* The "finger axis" is the direction along which the fingers open; it is the grip
  site's local x axis. With the gripper pointing straight down and no yaw it is
  world +y.
* An action is ``(7,)`` float64: ``[dx, dy, dz, rx, ry, rz, g]``. The first six
  entries are OSC_POSE deltas in [-1, 1] (world axes; rotation as an axis-angle
  vector); ``g`` is -1 to open and +1 to close the gripper. A held position action
  of 1 moves the hand about 1.25 cm per control step (20 Hz), a held rotation
  action of 1 about 0.067 rad per step.

The expert is a phase machine:

``approach`` (above the grasp point, gripper yawed) -> ``descend`` -> ``close`` ->
``lift`` -> ``carry`` (above the place target) -> ``lower`` -> ``release`` ->
``retreat``.

The grasp and the lift are planned by ``fourdvla.sim.grasp.GraspPlanner``, which this
expert extends with the phase machine that executes the plan.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fourdvla.sim.collision import collision_points
from fourdvla.sim.grasp import GraspPlanner

# Controller gains: action per metre of position error / per radian of orientation error.
POS_GAIN = 15.0
ROT_GAIN = 3.0

# Extra approach height per metre of horizontal distance still to go.
APPROACH_SLOPE = 0.5

# Control steps spent closing and opening the gripper (it takes 10-12 steps).
CLOSE_STEPS = 12
RELEASE_STEPS = 8

# Control steps in a row without a hold on the object after which it counts as dropped.
LOST_STEPS = 4

# Times the expert starts over after a failed grasp or a dropped object.
MAX_REGRASPS = 2


class PickPlaceExpert(GraspPlanner):
    """Phase-based pick-and-place expert using privileged state: the grasp planner's plan,
    executed by the phases ``approach`` ... ``retreat``. Arguments as ``GraspPlanner``'s."""

    def __init__(self, pick_body: str, place_body: str, task_hint: dict | None = None):
        super().__init__(pick_body, place_body, task_hint)
        self.phase = "approach"
        self._phase_steps = 0

    def reset(self, env) -> None:
        """Read the scene (after the settle steps, gripper open) and plan the grasp."""
        self._regrasps = 0
        super().reset(env)

    def _plan(self, env) -> None:
        """Plan the grasp from the pick body's pose now and restart at ``approach``."""
        super()._plan(env)
        self._goto("approach")

    def _servo(self, env, target: np.ndarray, max_speed: float = 1.0) -> np.ndarray:
        """Position and orientation part (6,) of an action moving the tool toward ``target``.

        Proportional control on the position error and on the orientation error to
        ``self._grasp_rot``; the position part is scaled down to at most ``max_speed``.
        """
        err = target - self._tool_pos(env)
        pos = np.clip(POS_GAIN * err, -1.0, 1.0)
        norm = np.abs(pos).max()
        if norm > max_speed:
            pos *= max_speed / norm
        rot = np.clip(ROT_GAIN * self._rot_error_vec(env), -1.0, 1.0)
        return np.concatenate([pos, rot])

    def _rot_error_vec(self, env) -> np.ndarray:
        """Rotation (axis-angle, world frame, radians) from current to planned orientation."""
        return Rotation.from_matrix(self._grasp_rot @ self._tool_rot(env).T).as_rotvec()

    def _holding(self, env) -> bool:
        """Whether the object sits in the fingers where it was grasped.

        False once, for ``LOST_STEPS`` control steps in a row, the object has moved more than
        3 cm from where it was grasped relative to the tool, or not both fingers touch it.
        (Contacts flicker while a thin wall is pinched, hence the count.)
        """
        model, data = env.sim.model, env.sim.data
        touching = set()
        for contact in data.contact[: data.ncon]:
            for mine, other in ((contact.geom1, contact.geom2), (contact.geom2, contact.geom1)):
                if model.geom_bodyid[other] in self._pick_bodies:
                    touching.update(f for f, geoms in self._finger_geoms.items() if mine in geoms)
        offset = self._tool_pos(env) - self._object_origin(env)
        held = len(touching) == 2 and np.linalg.norm(offset - self._hold_offset) < 0.03
        self._lost_steps = 0 if held else self._lost_steps + 1
        return self._lost_steps < LOST_STEPS

    def _goto(self, phase: str) -> None:
        self.phase = phase
        self._phase_steps = 0

    def _regrasp(self, env) -> None:
        """Start over from the object's current pose (at most ``MAX_REGRASPS`` times).

        The grasp that failed is not chosen again.
        """
        if self._regrasps < MAX_REGRASPS:
            self._regrasps += 1
            self._failed_grasps.append((self._grasp_local, self._grasp_axis))
            self._plan(env)

    def act(self, env) -> np.ndarray:
        """Next action (7,) for the current simulator state."""
        h = self.hint
        tool = self._tool_pos(env)
        self._phase_steps += 1
        n = self._phase_steps
        grip = 1.0 if self.phase in ("close", "lift", "carry", "lower") else -1.0

        if self.phase == "approach":
            # Funnel: stay higher while far from the grasp point, so the hand comes down on it
            # from above instead of sweeping low over its neighbours.
            target = self._grasp_point(env) + np.array([0.0, 0.0, h["approach_clearance"]])
            target[2] += APPROACH_SLOPE * max(np.linalg.norm(target[:2] - tool[:2]) - 0.02, 0.0)
            move = self._servo(env, target)
            err = target - tool
            aligned = np.linalg.norm(self._rot_error_vec(env)) < 0.08
            if np.linalg.norm(err[:2]) < 0.006 and abs(err[2]) < 0.03 and aligned:
                self._goto("descend")
                self._descend_z = [tool[2]]

        elif self.phase == "descend":
            target = self._grasp_point(env)
            move = self._servo(env, target)
            self._descend_z.append(tool[2])
            stalled = n > 6 and self._descend_z[-6] - tool[2] < 0.002
            close_enough = np.linalg.norm(target - tool) < 0.006 or (
                stalled and tool[2] - target[2] < 0.006
            )
            if stalled and not close_enough and self._regrasps < MAX_REGRASPS:
                self._regrasp(env)  # resting on something above the grasp point
            elif close_enough or stalled:
                self._close_at = target
                self._goto("close")

        elif self.phase == "close":
            move = self._servo(env, self._close_at)
            if n >= CLOSE_STEPS:
                self._hang = tool[2] - float(collision_points(env, self._pick)[:, 2].min())
                self._hold_offset = tool - self._object_origin(env)
                self._lost_steps = 0
                self._lift_path = self._plan_lift(env)
                self._goto("lift")

        elif self.phase == "lift":
            target = self._lift_path[0]
            final = len(self._lift_path) == 1
            move = self._servo(env, target, max_speed=1.0 if final else 0.3)
            if not self._holding(env):
                self._regrasp(env)
            elif final and tool[2] > target[2] - 0.02:
                self._goto("carry")
            elif not final and np.linalg.norm(target - tool) < 0.005:
                self._lift_path.pop(0)

        elif self.phase in ("carry", "lower"):
            xy_err = self._place_xy(env) - self._object_origin(env)[:2]
            if self.phase == "carry":
                z = self._carry_z()
            else:
                z = self._place_top + h["release_height"] + self._hang
            target = np.array([tool[0] + xy_err[0], tool[1] + xy_err[1], z])
            move = self._servo(env, target, max_speed=h["carry_speed"])
            if not self._holding(env):
                self._regrasp(env)
            elif self.phase == "carry" and np.linalg.norm(xy_err) < 0.01:
                self._goto("lower")
            elif self.phase == "lower" and tool[2] < z + 0.005 and np.linalg.norm(xy_err) < 0.01:
                self._release_at = tool
                self._goto("release")

        elif self.phase == "release":
            move = self._servo(env, self._release_at)
            if n >= RELEASE_STEPS:
                self._goto("retreat")

        else:  # retreat
            move = self._servo(env, tool + np.array([0.0, 0.0, 0.05]))

        return np.concatenate([move, [grip]]).astype(np.float64)

    @property
    def done(self) -> bool:
        """True once the object has been released."""
        return self.phase in ("release", "retreat")


def expert_for_task(suite_name: str, task_index: int, env) -> PickPlaceExpert:
    """Build the expert for task ``task_index`` of LIBERO suite ``suite_name``.

    The pick and place names come from the task's BDDL goal (``env.parsed_problem``), a single
    ``(On pick place)`` or ``(In pick place_region)``. Hints come from :data:`SUITE_HINTS`, then
    :data:`TASK_HINTS`.
    """
    goal = env.parsed_problem["goal_state"]
    if len(goal) != 1 or goal[0][0].lower() not in ("on", "in"):
        raise ValueError(f"not a single pick-and-place goal: {goal}")
    _, pick, place = goal[0]
    hint = {**SUITE_HINTS.get(suite_name, {}), **TASK_HINTS.get((suite_name, task_index), {})}
    return PickPlaceExpert(pick, place, hint)


# Per-suite hint overrides. libero_object: small grocery items standing or lying on the floor,
# picked across their middle and dropped into the basket from just above its rim.
SUITE_HINTS: dict[str, dict] = {
    "libero_object": {"grasp": "center", "grasp_depth": 0.03, "release_height": 0.02},
}

# Per-task hint overrides, keyed by (suite, task index). libero_spatial needs none: the grasp
# side is planned per episode from the scene.
TASK_HINTS: dict[tuple[str, int], dict] = {}
