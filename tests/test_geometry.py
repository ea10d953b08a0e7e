import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fourdvla.geometry import (
    ROTATION_FORMATS,
    backproject,
    change_robot_frame,
    crop_rgbd,
    intrinsics_from_fov,
    look_at,
    patch_depth,
    patch_points,
    project,
    resize_intrinsics,
    resize_rgbd,
    rigidity_error,
    rotation_from,
)
from fourdvla.synthetic import SyntheticScene


def random_pose(rng) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = rng.uniform(-1, 1, 3)
    return pose


def random_K(rng, height, width) -> np.ndarray:
    fx, fy = rng.uniform(50, 300, 2)
    return np.array(
        [
            [fx, rng.uniform(-1, 1), rng.uniform(0, width)],
            [0, fy, rng.uniform(0, height)],
            [0, 0, 1],
        ]
    )


def loop_backproject(depth, K, pose):
    """Equation (1), one pixel at a time."""
    height, width = depth.shape
    out = np.full((height, width, 3), np.nan)
    K_inv = np.linalg.inv(K)
    for v in range(height):
        for u in range(width):
            d = depth[v, u]
            if np.isfinite(d) and d > 0:
                p_cam = d * (K_inv @ np.array([u + 0.5, v + 0.5, 1.0]))
                out[v, u] = pose[:3, :3] @ p_cam + pose[:3, 3]
    return out


def test_backproject_matches_per_pixel_loop_numpy_and_torch():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 3.0, (7, 9))
    depth[1, 2] = 0.0
    depth[4, 5] = np.nan
    depth[6, 0] = np.inf
    K, pose = random_K(rng, 7, 9), random_pose(rng)
    expected = loop_backproject(depth, K, pose)
    got = backproject(depth, K, pose)
    assert isinstance(got, np.ndarray) and got.shape == (7, 9, 3)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12, equal_nan=True)
    got_t = backproject(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(pose))
    assert isinstance(got_t, torch.Tensor)
    np.testing.assert_allclose(got_t.numpy(), expected, rtol=1e-10, atol=1e-12, equal_nan=True)
    assert np.isnan(got[1, 2]).all() and np.isnan(got[4, 5]).all() and np.isnan(got[6, 0]).all()


def test_backproject_batched_and_broadcast():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 2.0, (3, 5, 6)).astype(np.float32)
    Ks = np.stack([random_K(rng, 5, 6) for _ in range(3)])
    poses = np.stack([random_pose(rng) for _ in range(3)])
    got = backproject(torch.from_numpy(depth), torch.from_numpy(Ks), torch.from_numpy(poses))
    assert got.shape == (3, 5, 6, 3)
    for b in range(3):
        expected = loop_backproject(depth[b].astype(np.float64), Ks[b], poses[b])
        np.testing.assert_allclose(got[b].numpy(), expected, rtol=1e-6, atol=1e-6)
    shared = backproject(depth, Ks[0], poses[0])  # one camera for the whole batch
    for b in range(3):
        expected = loop_backproject(depth[b].astype(np.float64), Ks[0], poses[0])
        np.testing.assert_allclose(shared[b], expected, rtol=1e-6, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_project_inverts_backproject(seed):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.1, 5.0, (4, 5))
    K, pose = random_K(rng, 4, 5), random_pose(rng)
    uv, z = project(backproject(depth, K, pose), K, pose)
    vv, uu = np.meshgrid(np.arange(4) + 0.5, np.arange(5) + 0.5, indexing="ij")
    np.testing.assert_allclose(uv, np.stack([uu, vv], -1), atol=1e-8)
    np.testing.assert_allclose(z, depth, rtol=1e-10)


def test_patch_depth_against_loops_and_mask():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 2.0, (6, 9))
    depth[rng.random((6, 9)) < 0.3] = 0.0
    depth[0:3, 0:3] = np.nan  # one block with nothing valid
    valid = rng.random((6, 9)) < 0.8
    mean, fraction = patch_depth(depth, 3, valid=valid)
    assert mean.shape == fraction.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            block = depth[3 * i : 3 * i + 3, 3 * j : 3 * j + 3]
            ok = valid[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] & np.isfinite(block) & (block > 0)
            assert fraction[i, j] == pytest.approx(ok.sum() / 9)
            if ok.any():
                assert mean[i, j] == pytest.approx(block[ok].mean())
            else:
                assert np.isnan(mean[i, j])
    with pytest.raises(ValueError, match="multiple of patch"):
        patch_depth(depth, 4)


@pytest.mark.parametrize(("patch", "needed"), [(10, 10), (14, 20)])
def test_patch_points_mask_at_the_ninety_percent_boundary(patch, needed):
    """Fewer than 10% valid pixels (over 90% masked) -> no point; exactly enough -> a point."""
    depth = np.zeros((patch, 3 * patch), dtype=np.float32)
    flat_blocks = [depth[:, k * patch : (k + 1) * patch].reshape(-1) for k in range(3)]
    for block, count in zip(flat_blocks, (needed - 1, needed, patch * patch), strict=True):
        block[:count] = 1.0
    for k, block in enumerate(flat_blocks):
        depth[:, k * patch : (k + 1) * patch] = block.reshape(patch, patch)
    K = np.array([[100.0, 0, 1.5 * patch], [0, 100.0, 0.5 * patch], [0, 0, 1]])
    points, mask = patch_points(depth, K, np.eye(4), patch, min_valid_fraction=0.1)
    assert mask.tolist() == [[False, True, True]]
    assert (points[0, 0] == 0).all()


def test_patch_points_are_patch_centres_lifted_with_the_mean_depth():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 2.0, (28, 42))
    depth[rng.random(depth.shape) < 0.5] = np.nan
    K, pose = random_K(rng, 28, 42), random_pose(rng)
    points, mask = patch_points(depth, K, pose, patch=14, min_valid_fraction=0.1)
    assert points.shape == (2, 3, 3) and mask.all()
    for i in range(2):
        for j in range(3):
            block = depth[14 * i : 14 * i + 14, 14 * j : 14 * j + 14]
            d = np.nanmean(block)
            centre = np.array([(j + 0.5) * 14, (i + 0.5) * 14, 1.0])
            expected = pose[:3, :3] @ (d * np.linalg.inv(K) @ centre) + pose[:3, 3]
            np.testing.assert_allclose(points[i, j], expected, rtol=1e-9)


def test_resize_keeps_geometry_consistent():
    scene = SyntheticScene()
    pose = look_at([1.2, 0.3, 0.8], [0.5, 0.0, 0.0])
    K = intrinsics_from_fov(240, 320, np.deg2rad(50))
    rgb, depth = scene.render(K, pose, 240, 320)
    small_rgb, small_depth, small_K = resize_rgbd(rgb, depth, K, (120, 160))
    assert small_rgb.shape == (120, 160, 3) and small_rgb.dtype == np.uint8
    np.testing.assert_allclose(small_K, intrinsics_from_fov(120, 160, np.deg2rad(50)))
    _, native_depth = scene.render(small_K, pose, 120, 160)
    # Nearest resizing picks a source pixel whose centre is within one source pixel.
    agree = np.isclose(small_depth, native_depth, atol=0.02)
    assert agree.mean() > 0.97
    # A non-uniform resize: a 3D point lands at the scaled image position.
    K2 = resize_intrinsics(K, (240, 320), (448, 448))
    uv, _ = project(np.array([0.5, 0.1, 0.0]), K, pose)
    uv2, _ = project(np.array([0.5, 0.1, 0.0]), K2, pose)
    np.testing.assert_allclose(uv2, uv * [448 / 320, 448 / 240])


def test_crop_keeps_geometry_consistent():
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.5, 2.0, (30, 40))
    rgb = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    K, pose = random_K(rng, 30, 40), random_pose(rng)
    crgb, cdepth, cK = crop_rgbd(rgb, depth, K, top=5, left=7, height=20, width=25)
    assert crgb.shape == (20, 25, 3) and cdepth.shape == (20, 25)
    np.testing.assert_allclose(
        backproject(cdepth, cK, pose), backproject(depth, K, pose)[5:25, 7:32]
    )
    with pytest.raises(ValueError, match="outside"):
        crop_rgbd(rgb, depth, K, top=20, left=0, height=20, width=10)


def test_look_at_uses_opencv_axes():
    pose = look_at([1.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    assert rigidity_error(pose) < 1e-12
    np.testing.assert_allclose(pose[:3, 2], np.array([-1.0, 0.0, -1.0]) / np.sqrt(2))  # z forward
    K = intrinsics_from_fov(100, 100, np.deg2rad(60))
    uv, _ = project(np.array([0.0, 0.0, 0.0]), K, pose)
    np.testing.assert_allclose(uv, [50, 50])  # the target is at the image centre
    uv_up, _ = project(np.array([0.0, 0.0, 0.2]), K, pose)
    assert uv_up[1] < 50  # higher in the world is higher in the image (smaller v)
    uv_right, _ = project(np.array([0.0, 0.2, 0.0]), K, pose)
    assert uv_right[0] > 50  # looking along -x with z up, +y is to the image right
    with pytest.raises(ValueError):
        look_at([0, 0, 1], [0, 0, 0])  # looking straight down along up


def psi(euler) -> np.ndarray:
    """Extrinsic x-y-z Euler angles to a matrix, written out: Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = euler
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_change_robot_frame_matches_the_appendix_equations():
    rng = np.random.default_rng(5)
    q = Rotation.random(random_state=rng)
    qm, t = q.as_matrix(), rng.uniform(-0.5, 0.5, 3)
    action = np.concatenate(
        [
            rng.uniform(-0.05, 0.05, (4, 3)),
            rng.uniform(-0.3, 0.3, (4, 3)),
            rng.integers(0, 2, (4, 1)),
        ],
        axis=1,
    )
    ee = np.concatenate([rng.uniform(-1, 1, (4, 3)), rng.uniform(-1, 1, (4, 3))], axis=1)
    cams = np.stack([random_pose(rng) for _ in range(4)])
    inputs = [a.copy() for a in (action, ee, cams)]
    out = change_robot_frame(
        q, t, action=action, ee_pose=ee, cam_to_base=cams, action_rotation="euler_xyz"
    )
    for passed, kept in zip((action, ee, cams), inputs, strict=True):
        np.testing.assert_array_equal(passed, kept)
    for i in range(4):
        np.testing.assert_allclose(out.action[i, :3], qm @ action[i, :3], atol=1e-12)
        np.testing.assert_allclose(
            psi(out.action[i, 3:6]), qm @ psi(action[i, 3:6]) @ qm.T, atol=1e-10
        )
        assert out.action[i, 6] == action[i, 6]
        np.testing.assert_allclose(out.ee_pose[i, :3], qm @ ee[i, :3] + t, atol=1e-12)
        np.testing.assert_allclose(psi(out.ee_pose[i, 3:6]), qm @ psi(ee[i, 3:6]), atol=1e-10)
        np.testing.assert_allclose(out.cam_to_base[i, :3, :3], qm @ cams[i, :3, :3], atol=1e-12)
        np.testing.assert_allclose(out.cam_to_base[i, :3, 3], qm @ cams[i, :3, 3] + t, atol=1e-12)
    # Unset quantities stay None.
    assert change_robot_frame(q, t, action=action, action_rotation="rotvec").cam_to_base is None


def test_the_rotation_delta_is_conjugated_in_the_datas_own_parametrisation():
    # The example: the frame rotated by Rz(90 deg). As an axis-angle vector (LIBERO's OSC
    # action) the delta's axis turns with the frame; Euler conjugation gives another vector.
    q = Rotation.from_euler("z", 90, degrees=True)
    action = np.array([0.1, 0.2, 0.3, 0.6, -0.4, 0.3, 1.0])
    rotvec = change_robot_frame(q, np.zeros(3), action=action, action_rotation="rotvec").action
    np.testing.assert_allclose(rotvec, [-0.2, 0.1, 0.3, 0.4, 0.6, 0.3, 1.0], atol=1e-12)
    euler = change_robot_frame(q, np.zeros(3), action=action, action_rotation="euler_xyz").action
    np.testing.assert_allclose(euler[3:6], [0.473, 0.547, 0.560], atol=1e-3)
    # Each is the same physical rotation as the conjugated delta, read in its own format.
    for fmt, out in (("rotvec", rotvec), ("euler_xyz", euler)):
        expected = q * rotation_from(action[3:6], fmt) * q.inv()
        assert (rotation_from(out[3:6], fmt) * expected.inv()).magnitude() < 1e-12
    # A rotation vector beyond pi (a scaled controller command) is rotated, not wrapped.
    big = np.array([0, 0, 0, 0, 0, 4.0, 0])
    out = change_robot_frame(q, np.zeros(3), action=big, action_rotation="rotvec").action
    np.testing.assert_allclose(out[3:6], [0, 0, 4.0], atol=1e-12)
    with pytest.raises(ValueError, match="action_rotation: needed"):
        change_robot_frame(q, np.zeros(3), action=action)
    with pytest.raises(ValueError, match="not one of"):
        change_robot_frame(q, np.zeros(3), action=action, action_rotation="quat")


@pytest.mark.parametrize("fmt", ROTATION_FORMATS)
def test_a_frame_change_and_its_inverse_round_trip(fmt):
    rng = np.random.default_rng(8)
    q, t = Rotation.random(random_state=rng), rng.uniform(-0.5, 0.5, 3)
    action = np.c_[rng.uniform(-1, 1, (5, 6)), rng.integers(0, 2, (5, 1))]
    ee = rng.uniform(-1, 1, (5, 6))
    there = change_robot_frame(q, t, action=action, ee_pose=ee, action_rotation=fmt)
    back = change_robot_frame(
        q.inv(), -q.inv().apply(t), action=there.action, ee_pose=there.ee_pose, action_rotation=fmt
    )
    np.testing.assert_allclose(back.action, action, atol=1e-9)
    for got, want in zip(back.ee_pose, ee, strict=True):  # Euler angles are equal as rotations
        np.testing.assert_allclose(got[:3], want[:3], atol=1e-9)
        assert (
            rotation_from(got[3:], "euler_xyz") * rotation_from(want[3:], "euler_xyz").inv()
        ).magnitude() < 1e-9


def test_changed_camera_poses_move_the_backprojected_scene_rigidly():
    rng = np.random.default_rng(6)
    depth = rng.uniform(0.5, 2.0, (5, 5))
    K, pose = random_K(rng, 5, 5), random_pose(rng)
    q, t = Rotation.random(random_state=rng), rng.uniform(-1, 1, 3)
    moved = change_robot_frame(q, t, cam_to_base=pose).cam_to_base
    before, after = backproject(depth, K, pose), backproject(depth, K, moved)
    np.testing.assert_allclose(after, before @ q.as_matrix().T + t, atol=1e-10)
