"""Camera geometry in the robot base frame.

Conventions (see ``docs/conventions.md``):

- Lengths in metres, angles in radians.
- Camera axes are OpenCV's: x right, y down, z forward. Depth is metric z-depth (the z
  coordinate of the point in the camera frame), not the distance along the ray.
- ``K`` (3, 3) maps camera-frame points to continuous image coordinates in pixels of the image it
  belongs to. Pixel (row v, column u) covers the square [u, u + 1) x [v, v + 1) and is sampled at
  its centre (u + 0.5, v + 0.5). With this convention resizing an image by (sx, sy) scales K's
  first two rows exactly, with no half-pixel correction.
- ``cam_to_base`` (4, 4) is the rigid transform taking camera-frame points to the robot base frame:
  p_base = R p_cam + T.
- Euler angles use scipy's extrinsic ``"xyz"`` convention (roll about base x, then pitch about
  base y, then yaw about base z).

Array functions accept numpy arrays or torch tensors and return the same kind they were given;
all but :func:`project` (one camera) take any leading batch dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

EULER = "xyz"
# How an action's (or a pose's) three rotation values are parametrised; the data records which
# (episode metadata "action_rotation"): "rotvec" is an axis-angle vector (robosuite / LIBERO's OSC
# controller), "euler_xyz" scipy's extrinsic "xyz" Euler angles (the DROID conversion).
ROTATION_FORMATS = ("rotvec", "euler_xyz")


def _tensor(x) -> torch.Tensor:
    t = torch.as_tensor(x)
    return t if t.is_floating_point() else t.to(torch.float32)


def _common_dtype(*arrays: torch.Tensor) -> torch.dtype:
    dtype = torch.float32
    for a in arrays:
        dtype = torch.promote_types(dtype, a.dtype)
    return dtype


def _back(x: torch.Tensor, as_numpy: bool):
    return x.numpy() if as_numpy else x


def valid_depth(depth):
    """Mask of usable depth pixels: finite and > 0 metres (0 or non-finite means missing)."""
    if isinstance(depth, np.ndarray):
        return np.isfinite(depth) & (depth > 0)
    return torch.isfinite(depth) & (depth > 0)


def pixel_centres(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel-centre coordinates (H, W, 3): [u + 0.5, v + 0.5, 1] at row v, column u."""
    u = torch.arange(width, dtype=dtype, device=device) + 0.5
    v = torch.arange(height, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)


def backproject(depth, K, cam_to_base):
    """Equation (1) of the paper: lift every pixel's depth to a 3D point in the robot base frame.

    Args:
        depth: (..., H, W) metric z-depth in metres; 0 or non-finite marks a missing pixel.
        K: (..., 3, 3) intrinsics in pixels of this image.
        cam_to_base: (..., 4, 4) rigid camera-to-robot-base transform.

    Returns:
        (..., H, W, 3) points in metres in the robot base frame, P = R (D K^-1 [u+.5, v+.5, 1]) + T.
        Missing pixels are NaN. Batch dimensions broadcast.
    """
    as_numpy = isinstance(depth, np.ndarray)
    d, k, pose = _tensor(depth), _tensor(K), _tensor(cam_to_base)
    dtype = _common_dtype(d, k, pose)
    d, k, pose = d.to(dtype), k.to(dtype), pose.to(dtype)
    height, width = d.shape[-2:]
    pixels = pixel_centres(height, width, dtype=dtype, device=d.device)
    rays = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(k), pixels)
    points_cam = rays * d[..., None]
    rotation, translation = pose[..., :3, :3], pose[..., :3, 3]
    points = torch.einsum("...ij,...hwj->...hwi", rotation, points_cam)
    points = points + translation[..., None, None, :]
    points = torch.where(valid_depth(d)[..., None], points, torch.nan)
    return _back(points, as_numpy)


def project(points, K, cam_to_base):
    """Project base-frame points into the image: the inverse of :func:`backproject`.

    Args:
        points: (..., 3) points in metres in the robot base frame.
        K: (3, 3) intrinsics; cam_to_base: (4, 4) camera-to-base transform (one camera).

    Returns:
        (uv, depth): uv (..., 2) continuous image coordinates (u, v) in pixels, so the pixel that
        contains the point is (row floor(v), column floor(u)); depth (...,) camera z in metres.
    """
    as_numpy = isinstance(points, np.ndarray)
    p, k, pose = _tensor(points), _tensor(K), _tensor(cam_to_base)
    dtype = _common_dtype(p, k, pose)
    p, k, pose = p.to(dtype), k.to(dtype), pose.to(dtype)
    base_to_cam = torch.linalg.inv(pose)
    p_cam = p @ base_to_cam[:3, :3].T + base_to_cam[:3, 3]
    z = p_cam[..., 2]
    uvw = p_cam @ k.T
    uv = uvw[..., :2] / uvw[..., 2:3]
    return _back(uv, as_numpy), _back(z, as_numpy)


def patch_depth(depth, patch: int, valid=None):
    """Mean depth over the valid pixels of each patch x patch block.

    Args:
        depth: (..., H, W) metric depth in metres; H and W must be multiples of ``patch``.
        patch: block size in pixels.
        valid: optional (..., H, W) bool mask; defaults to :func:`valid_depth`.

    Returns:
        (mean, fraction), both (..., H / patch, W / patch): the mean depth in metres of the valid
        pixels (NaN where a block has none) and the fraction of valid pixels in each block.
    """
    as_numpy = isinstance(depth, np.ndarray)
    d = _tensor(depth)
    height, width = d.shape[-2:]
    if patch < 1 or height % patch or width % patch:
        raise ValueError(f"depth: size {height}x{width} is not a multiple of patch {patch}")
    ok = (
        valid_depth(d)
        if valid is None
        else torch.as_tensor(valid, dtype=torch.bool) & valid_depth(d)
    )
    blocks = (*d.shape[:-2], height // patch, patch, width // patch, patch)
    total = torch.where(ok, d, 0).reshape(blocks).sum(dim=(-3, -1))
    count = ok.reshape(blocks).sum(dim=(-3, -1))
    mean = torch.where(count > 0, total / count.clamp(min=1), torch.nan)
    fraction = count.to(d.dtype) / (patch * patch)
    return _back(mean, as_numpy), _back(fraction, as_numpy)


def patch_points(depth, K, cam_to_base, patch: int, min_valid_fraction: float = 0.1):
    """3D points at the centres of the patch grid, from each patch's mean valid depth.

    This is the paper's downsampled depth map D (one value per vision-encoder patch) lifted with
    equation (1). A patch whose valid pixels are fewer than ``min_valid_fraction`` of its pixels
    gets no point: the paper skips the 3D feature where over 90% of a patch is masked.

    Args:
        depth: (..., H, W) metric depth in metres (0 or non-finite = missing).
        K: (..., 3, 3) intrinsics of the depth image; cam_to_base: (..., 4, 4).
        patch: patch size in pixels (14 for InternViT).
        min_valid_fraction: smallest fraction of valid pixels a patch needs.

    Returns:
        (points, mask): points (..., H/patch, W/patch, 3) in metres in the robot base frame, 0 where
        the mask is False; mask (..., H/patch, W/patch) bool.
    """
    as_numpy = isinstance(depth, np.ndarray)
    d = _tensor(depth)
    mean, fraction = patch_depth(d, patch)
    # Compare counts, not fractions, so that exactly 10% of the pixels passes at 0.1.
    min_count = max(1, math.ceil(min_valid_fraction * patch * patch - 1e-9))
    mask = torch.round(fraction * patch * patch) >= min_count
    # Patch-grid intrinsics: patch (i, j) has its centre at ((j + 0.5) p, (i + 0.5) p).
    k = scale_intrinsics(_tensor(K), 1.0 / patch, 1.0 / patch)
    points = backproject(torch.where(mask, mean, 0), k, _tensor(cam_to_base))
    points = torch.where(mask[..., None], points, 0)
    return _back(points, as_numpy), _back(mask, as_numpy)


def scale_intrinsics(K, sx: float, sy: float):
    """Intrinsics of the same camera after scaling the image by sx (width) and sy (height)."""
    as_numpy = isinstance(K, np.ndarray)
    k = _tensor(K).clone()
    k[..., 0, :] = k[..., 0, :] * sx
    k[..., 1, :] = k[..., 1, :] * sy
    return _back(k, as_numpy)


def resize_intrinsics(K, src_hw: tuple[int, int], dst_hw: tuple[int, int]):
    """Intrinsics after resizing an image from ``src_hw`` to ``dst_hw`` (height, width) pixels."""
    return scale_intrinsics(K, dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0])


def crop_intrinsics(K, top: int, left: int):
    """Intrinsics after cropping an image so that pixel (top, left) becomes (0, 0)."""
    as_numpy = isinstance(K, np.ndarray)
    k = _tensor(K).clone()
    k[..., 0, 2] = k[..., 0, 2] - left
    k[..., 1, 2] = k[..., 1, 2] - top
    return _back(k, as_numpy)


def resize_rgb(rgb, size: tuple[int, int]):
    """Resize (..., H, W, 3) uint8 images to ``size`` = (height, width), antialiased bilinear.

    Pixel centres are aligned (``align_corners=False``), matching :func:`resize_intrinsics`.
    """
    as_numpy = isinstance(rgb, np.ndarray)
    x = torch.as_tensor(rgb)
    if tuple(x.shape[-3:-1]) == tuple(size):
        return rgb
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).float()
    y = F.interpolate(x, size=tuple(size), mode="bilinear", antialias=True, align_corners=False)
    y = y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).reshape(*lead, *size, 3)
    return _back(y.contiguous(), as_numpy)


def resize_depth(depth, size: tuple[int, int]):
    """Resize (..., H, W) depth to ``size`` = (height, width) by nearest pixel centre.

    Nearest keeps missing pixels missing and never blends a foreground depth with the background
    (blending would invent points floating between objects).
    """
    as_numpy = isinstance(depth, np.ndarray)
    d = torch.as_tensor(depth)
    if tuple(d.shape[-2:]) == tuple(size):
        return depth
    lead = d.shape[:-2]
    y = F.interpolate(d.reshape(-1, 1, *d.shape[-2:]), size=tuple(size), mode="nearest-exact")
    return _back(y.reshape(*lead, *size).contiguous(), as_numpy)


def resize_rgbd(rgb, depth, K, size: tuple[int, int]):
    """Resize an RGB-D view to ``size`` = (height, width); returns (rgb, depth, K) consistent."""
    src = tuple(rgb.shape[-3:-1])
    return resize_rgb(rgb, size), resize_depth(depth, size), resize_intrinsics(K, src, size)


def crop_box(height: int, width: int, area: float, rng=None) -> tuple[int, int, int, int]:
    """(top, left, height, width) in pixels of a box covering ``area`` of a height x width image
    with the image's aspect ratio: centred, or at a random place drawn from the numpy Generator
    ``rng`` (OpenVLA's random crop)."""
    side = math.sqrt(area)
    h, w = max(1, round(height * side)), max(1, round(width * side))
    if rng is None:
        return (height - h) // 2, (width - w) // 2, h, w
    return int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w


def crop_rgbd(rgb, depth, K, top: int, left: int, height: int, width: int):
    """Crop an RGB-D view to the box with corner (top, left) and the given size, in pixels."""
    H, W = rgb.shape[-3:-1]
    if top < 0 or left < 0 or height < 1 or width < 1 or top + height > H or left + width > W:
        raise ValueError(
            f"crop box ({top}, {left}, {height}, {width}) is outside the {H}x{W} image"
        )
    rows, cols = slice(top, top + height), slice(left, left + width)
    return rgb[..., rows, cols, :], depth[..., rows, cols], crop_intrinsics(K, top, left)


def intrinsics_from_fov(height: int, width: int, fovy: float):
    """Pinhole K (3, 3) with square pixels, vertical field of view ``fovy`` (radians), centred."""
    f = 0.5 * height / math.tan(fovy / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float64)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-base transform (4, 4) of a camera at ``eye`` looking at ``target`` (metres, base).

    OpenCV axes: z points from eye to target, x to the image right, y to the image bottom, so
    that ``up`` (base frame) appears towards the top of the image.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    if np.linalg.norm(forward) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def rigidity_error(pose) -> float:
    """How far a (4, 4) matrix is from a rigid transform: max |R^T R - I|, |det R - 1|, last row;
    for a stack (..., 4, 4), the largest over the stack (in one pass: an episode's poses)."""
    pose = np.asarray(pose, dtype=np.float64)
    rotation = pose[..., :3, :3]
    return float(
        max(
            np.abs(np.swapaxes(rotation, -1, -2) @ rotation - np.eye(3)).max(),
            np.abs(np.linalg.det(rotation) - 1.0).max(),
            np.abs(pose[..., 3, :] - [0, 0, 0, 1]).max(),
        )
    )


def rotation_from(values, rotation: str) -> Rotation:
    """(..., 3) rotation values in the format ``rotation`` (``ROTATION_FORMATS``) -> Rotation."""
    if rotation == "rotvec":
        return Rotation.from_rotvec(values)
    if rotation == "euler_xyz":
        return Rotation.from_euler(EULER, values)
    raise ValueError(f"rotation: {rotation!r} is not one of {ROTATION_FORMATS}")


def rotation_to(rot: Rotation, rotation: str) -> np.ndarray:
    """Rotation -> (..., 3) values in the format ``rotation`` (``ROTATION_FORMATS``)."""
    if rotation == "rotvec":
        return rot.as_rotvec()
    if rotation == "euler_xyz":
        return rot.as_euler(EULER)
    raise ValueError(f"rotation: {rotation!r} is not one of {ROTATION_FORMATS}")


@dataclass(frozen=True)
class FrameChange:
    """Quantities re-expressed in a rotated and translated robot frame (None where not given)."""

    action: np.ndarray | None = None
    ee_pose: np.ndarray | None = None
    cam_to_base: np.ndarray | None = None


def change_robot_frame(
    q: Rotation,
    t,
    action=None,
    ee_pose=None,
    cam_to_base=None,
    *,
    action_rotation: str | None = None,
    pose_rotation: str = "euler_xyz",
) -> FrameChange:
    """The coordinate-system-chaos transforms of the paper's appendix (equation 6).

    The robot frame is rotated by ``q`` and translated by ``t`` (metres); a point p becomes
    q p + t. With psi the map from three rotation values to a rotation matrix:

    - action (..., 7) [dx, dy, dz, 3 rotation values, gripper] with ``action_rotation`` (required
      with an action, since the data decides: "rotvec" for LIBERO's OSC actions, "euler_xyz" for
      the DROID conversion): dx' = q dx, dtheta' = psi^-1(q psi(dtheta) q^T), gripper unchanged.
      For a rotation vector this is dtheta' = q dtheta, linear, so it holds in any units (LIBERO's
      controller units are a rotation vector scaled by 2); the paper's equation writes psi as
      Euler angles, which is right only for data whose actions are Euler angles.
    - ee_pose (..., 6) [x, y, z, 3 rotation values] with ``pose_rotation`` (the proprioception
      of LIBERO and DROID episodes is position + extrinsic xyz Euler): x' = q x + t,
      theta' = psi^-1(q psi(theta));
    - cam_to_base (..., 4, 4) [R | T]: R' = q R, T' = q T + t.
    """
    qm = q.as_matrix()
    t = np.asarray(t, dtype=np.float64)
    out = {}
    if action is not None:
        if action_rotation is None:
            raise ValueError(f"action_rotation: needed with an action, one of {ROTATION_FORMATS}")
        a = np.array(action, dtype=np.float64)
        flat = a.reshape(-1, a.shape[-1])
        flat[:, :3] = flat[:, :3] @ qm.T
        if action_rotation == "rotvec":  # q exp([r]) q^T = exp([q r]): exact at any scale
            flat[:, 3:6] = flat[:, 3:6] @ qm.T
        else:
            delta = rotation_from(flat[:, 3:6], action_rotation)
            flat[:, 3:6] = rotation_to(q * delta * q.inv(), action_rotation)
        out["action"] = flat.reshape(a.shape)
    if ee_pose is not None:
        p = np.array(ee_pose, dtype=np.float64)
        flat = p.reshape(-1, 6)
        flat[:, :3] = flat[:, :3] @ qm.T + t
        flat[:, 3:6] = rotation_to(q * rotation_from(flat[:, 3:6], pose_rotation), pose_rotation)
        out["ee_pose"] = flat.reshape(p.shape)
    if cam_to_base is not None:
        pose = np.array(cam_to_base, dtype=np.float64)
        pose[..., :3, :3] = qm @ pose[..., :3, :3]
        pose[..., :3, 3] = pose[..., :3, 3] @ qm.T + t
        out["cam_to_base"] = pose
    return FrameChange(**out)
