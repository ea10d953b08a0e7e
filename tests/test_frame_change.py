"""The coordinate-chaos frame change against LIBERO's own controller: a LIBERO action's rotation
is an axis-angle vector, so only the "rotvec" conjugation describes, in a rotated robot frame, the
motion the controller commands (a frame change reading Euler angles for every dataset broke it)."""

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from scipy.spatial.transform import Rotation

from fourdvla.geometry import change_robot_frame
from fourdvla.sim import LiberoEnv

POSITION_SCALE, ROTATION_SCALE = 0.05, 0.5  # OSC_POSE output_max: metres and radians per unit


@pytest.fixture(scope="module")
def env():
    env = LiberoEnv("libero_spatial", 0, cameras=(), hard_reset=False)
    yield env
    env.close()


def commanded_motion(env, action) -> tuple[np.ndarray, np.ndarray]:
    """Step once; the controller's goal relative to the end effector before the step, in the
    robot base frame: (translation in metres, rotation vector in radians)."""
    controller = env.raw.robots[0].controller
    site = env.sim.model.site_name2id(controller.eef_name)
    rotation_before = env.sim.data.site_xmat[site].reshape(3, 3).copy()
    position_before = env.sim.data.site_xpos[site].copy()
    env.step(action, render=False)
    base = env.base_pose()[:3, :3]  # world -> base: the controller works in the world frame
    translation = base.T @ (controller.goal_pos - position_before)
    rotation = base.T @ controller.goal_ori @ rotation_before.T @ base
    return translation, Rotation.from_matrix(rotation).as_rotvec()


def test_a_rotated_frames_action_describes_the_motion_libero_commands(env):
    action = np.array([0.3, -0.2, 0.1, 0.6, -0.4, 0.3, 0.0])
    env.reset(0, render=False)
    translation, rotation = commanded_motion(env, action)
    # The controller reads the action as base-frame deltas with an axis-angle rotation.
    np.testing.assert_allclose(translation, POSITION_SCALE * action[:3], atol=2e-4)
    np.testing.assert_allclose(rotation, ROTATION_SCALE * action[3:6], atol=2e-4)

    for degrees in (15, 30, 90):
        q = Rotation.from_euler("z", degrees, degrees=True) * Rotation.from_euler(
            "x", 20, degrees=True
        )
        t = np.array([0.3, -0.2, 0.1])
        # The same commanded motion seen from the rotated frame (a displacement ignores t).
        seen_translation = q.apply(translation)
        seen_rotation = (q * Rotation.from_rotvec(rotation) * q.inv()).as_rotvec()
        moved = change_robot_frame(q, t, action=action, action_rotation="rotvec").action
        np.testing.assert_allclose(POSITION_SCALE * moved[:3], seen_translation, atol=2e-4)
        np.testing.assert_allclose(ROTATION_SCALE * moved[3:6], seen_rotation, atol=2e-4)
        assert moved[6] == action[6]
        # Transformed back, the action moves the end effector as the original does.
        back = change_robot_frame(
            q.inv(), -q.inv().apply(t), action=moved, action_rotation="rotvec"
        ).action
        env.reset(0, render=False)
        again = commanded_motion(env, back)
        np.testing.assert_allclose(again[0], translation, atol=1e-9)
        np.testing.assert_allclose(again[1], rotation, atol=1e-9)
        # Reading LIBERO's rotation as Euler angles (equation 6 as printed) misdescribes it.
        euler = change_robot_frame(q, t, action=action, action_rotation="euler_xyz").action
        assert np.abs(ROTATION_SCALE * euler[3:6] - seen_rotation).max() > 0.01
