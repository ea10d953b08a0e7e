"""The observation contract and its validation.

One observation is a plain dict::

    {
        "instruction": str,
        "cameras": {
            name: {
                "rgb": (H, W, 3) uint8,
                "depth": (H, W) float metric z-depth in metres, 0 or non-finite = missing,
                "K": (3, 3) intrinsics in pixels of this image,
                "cam_to_base": (4, 4) rigid camera-to-robot-base transform,
            },
        },
        "state": optional (D,) proprioception,
    }

Pixel (row v, column u) is the point (u + 0.5, v + 0.5) in the image coordinates that K maps to.
:func:`validate_observation` raises a ``ValueError`` naming the offending field; missing depth
pixels are not errors.

Finite is not enough: the model lifts every pixel to a point (its depth along the pixel's ray,
turned and moved by ``cam_to_base``) and computes in float32, where 3e38 m of depth, a 1e300 m
translation or a focal length of 1e-300 px overflow to inf and NaN. So the geometry is bounded to
physical ranges (``MAX_DEPTH_M``, ``FOCAL_RANGE_PX``, ``MAX_PRINCIPAL_PX``,
``MAX_TRANSLATION_M``): within them, for images under a million pixels a side, no point is
farther than about 1e11 m, finite in float32 and bfloat16 by 27 orders of magnitude.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from fourdvla.geometry import rigidity_error

RIGID_TOLERANCE = 1e-3
# The physical ranges of the geometry (see the module docstring). Depth beyond a kilometre is no
# measurement of a robot's camera; focal lengths from 0.1 px (a field of view near 180 degrees on
# a tiny image) to 1e6 px (a telescope); the principal point within a million pixels of the
# image's corner; skew at most fx (pixel axes at least 45 degrees apart); cameras within a
# kilometre of the robot base.
MAX_DEPTH_M = 1e3
FOCAL_RANGE_PX = (0.1, 1e6)
MAX_PRINCIPAL_PX = 1e6
MAX_TRANSLATION_M = 1e3
# One action: [dx, dy, dz, 3 rotation-delta values, gripper] in the robot base frame.
ACTION_DIM = 7


def _array(value, field: str) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu()
        if str(value.dtype) == "torch.bfloat16":  # numpy has no bfloat16
            value = value.float()
        value = value.numpy()
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value)
        except Exception as exc:  # noqa: BLE001 - any conversion failure is a bad field
            raise ValueError(f"{field}: cannot be read as an array ({exc})") from None
    return value


def _finite(value, field: str, shape: tuple[int, ...]) -> np.ndarray:
    array = _array(value, field)
    if array.shape != shape:
        raise ValueError(f"{field}: must have shape {shape}, got {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or not np.isfinite(array).all():
        raise ValueError(f"{field}: must be finite numbers")
    return array.astype(np.float64)


def validate_calibration(
    K, cam_to_base, fields: tuple[str, str], steps: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Check one camera's calibration, or a stack of one per step: the one rule that the
    observation contract and the episode store share, so stored data is never refused when it is
    served.

    Args:
        K: (3, 3) intrinsics in pixels, or (steps, 3, 3): finite, of the pinhole form
            [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy in ``FOCAL_RANGE_PX`` (hence
            invertible, det K = fx fy), |s| <= fx and |cx|, |cy| <= ``MAX_PRINCIPAL_PX``.
        cam_to_base: (4, 4) camera-to-robot-base transform, or (steps, 4, 4): finite, rigid
            within ``RIGID_TOLERANCE`` (``geometry.rigidity_error``) in every step, its
            translation (metres) at most ``MAX_TRANSLATION_M`` from the base.
        fields: the names the errors give K and cam_to_base.
        steps: None for one camera's arrays, else the length of the stacks.

    Returns:
        K and cam_to_base as float64 arrays.

    Raises:
        ValueError: naming the field.
    """
    lead = () if steps is None else (steps,)
    K = _finite(K, fields[0], (*lead, 3, 3))
    pinhole = (
        np.allclose(K[..., 2, :], [0, 0, 1])
        and (K[..., 1, 0] == 0).all()
        and (K[..., 0, 0] > 0).all()
        and (K[..., 1, 1] > 0).all()
    )
    if not pinhole:
        raise ValueError(
            f"{fields[0]}: not a pinhole intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
            " with fx, fy > 0 (singular or malformed)"
        )
    _check_intrinsics_ranges(K, fields[0])
    pose = _finite(cam_to_base, fields[1], (*lead, 4, 4))
    error = rigidity_error(pose)
    if error > RIGID_TOLERANCE:
        raise ValueError(
            f"{fields[1]}: not a rigid transform (rotation not orthonormal with det +1, or last"
            f" row not [0, 0, 0, 1]; error {error:.2g})"
        )
    distance = np.abs(pose[..., :3, 3]).max()
    if distance > MAX_TRANSLATION_M:
        raise ValueError(
            f"{fields[1]}: translation of {distance:.3g} m is beyond {MAX_TRANSLATION_M:g} m from "
            "the robot base (metres expected)"
        )
    return K, pose


def _check_intrinsics_ranges(K: np.ndarray, field: str) -> None:
    """ValueError unless pinhole ``K`` (pixels) is in the physical ranges of the module's
    constants, so that its inverse's rays stay finite in float32."""
    low, high = FOCAL_RANGE_PX
    focal = np.stack([K[..., 0, 0], K[..., 1, 1]])
    if not ((focal >= low) & (focal <= high)).all():
        raise ValueError(
            f"{field}: focal lengths fx, fy must be within {low:g}..{high:g} pixels, got "
            f"{focal.min():.3g}..{focal.max():.3g}"
        )
    principal = np.abs(np.stack([K[..., 0, 2], K[..., 1, 2]])).max()
    if principal > MAX_PRINCIPAL_PX:
        raise ValueError(
            f"{field}: principal point {principal:.3g} pixels from the image corner, beyond "
            f"{MAX_PRINCIPAL_PX:g}"
        )
    if (np.abs(K[..., 0, 1]) > K[..., 0, 0]).any():
        raise ValueError(f"{field}: skew larger than fx (pixel axes under 45 degrees apart)")


def validate_camera(camera, name: str) -> dict[str, np.ndarray]:
    """Check one camera entry of the contract; return it with numpy arrays (depth as float32)."""
    where = f"cameras[{name!r}]"
    if not isinstance(camera, dict):
        raise ValueError(f"{where}: must be a dict with rgb, depth, K and cam_to_base")
    for key in ("rgb", "depth", "K", "cam_to_base"):
        if key not in camera:
            raise ValueError(f"{where}['{key}']: missing")
    rgb = _array(camera["rgb"], f"{where}['rgb']")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{where}['rgb']: must have shape (H, W, 3), got {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"{where}['rgb']: must be uint8, got {rgb.dtype}")
    if rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise ValueError(f"{where}['rgb']: empty image {rgb.shape}")

    depth = _array(camera["depth"], f"{where}['depth']")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"{where}['depth']: must have shape (H, W), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        hint = " (millimetres? divide by 1000)" if np.issubdtype(depth.dtype, np.integer) else ""
        raise ValueError(f"{where}['depth']: must be float metres, got {depth.dtype}{hint}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(
            f"{where}['depth']: size {depth.shape} differs from rgb size {rgb.shape[:2]}"
        )
    if (depth < 0).any():  # NaN compares False: missing, not negative
        raise ValueError(
            f"{where}['depth']: negative values; z-depth is >= 0 metres (mark missing pixels "
            "with 0 or NaN)"
        )
    measured = depth[np.isfinite(depth)]  # inf stays "missing"
    if measured.size and measured.max() > MAX_DEPTH_M:
        raise ValueError(
            f"{where}['depth']: values beyond {MAX_DEPTH_M:g} m (up to {measured.max():.3g}); "
            "z-depth is in metres (mark missing pixels with 0 or NaN)"
        )

    K, pose = validate_calibration(
        camera["K"], camera["cam_to_base"], (f"{where}['K']", f"{where}['cam_to_base']")
    )
    # Contiguous copies where needed: a flipped view (image[::-1], LIBERO's usual fix) has
    # negative strides, which torch cannot wrap.
    return {
        "rgb": np.ascontiguousarray(rgb),
        "depth": np.ascontiguousarray(depth, dtype=np.float32),
        "K": K,
        "cam_to_base": pose,
    }


def validate_observation(observation, required_cameras: Iterable[str] = ()) -> dict:
    """Check an observation against the contract; return a normalised copy (numpy arrays).

    Args:
        observation: the observation dict.
        required_cameras: camera names that must be present (the model's views).

    Raises:
        ValueError: naming the field that breaks the contract.
    """
    if not isinstance(observation, dict):
        raise ValueError(f"observation: must be a dict, got {type(observation).__name__}")
    instruction = observation.get("instruction")
    if instruction is None:
        raise ValueError("instruction: missing")
    check_instruction_text(instruction)
    required_cameras = list(required_cameras)  # may be a one-pass iterator
    cameras = observation.get("cameras")
    if not isinstance(cameras, dict) or not cameras:
        raise ValueError("cameras: must be a non-empty dict of camera name -> camera")
    names = [name for name in cameras if not isinstance(name, str)]
    if names:
        raise ValueError(f"cameras: names must be strings, got {names[0]!r}"[:200])
    for name in required_cameras:
        if name not in cameras:
            raise ValueError(f"cameras[{name!r}]: missing (have {sorted(cameras)})")
    names = required_cameras or list(cameras)
    out = {
        "instruction": instruction,
        "cameras": {name: validate_camera(cameras[name], name) for name in names},
    }
    if observation.get("state") is not None:
        state = _array(observation["state"], "state")
        if state.ndim != 1 or not np.issubdtype(state.dtype, np.number):
            raise ValueError(f"state: must be a 1-D numeric array, got shape {state.shape}")
        # Finite in float32, the dtype the model reads it in (1e300 is finite in float64 only).
        with np.errstate(over="ignore"):
            out["state"] = state.astype(np.float32)
        if not np.isfinite(out["state"]).all():
            raise ValueError("state: must be finite (in float32: |values| < 3.4e38)")
    return out


def check_instruction_text(instruction) -> str:
    """``instruction`` if it is a non-empty string that UTF-8 can encode (no lone surrogate,
    which JSON's \\ud800 escapes can carry and no tokenizer reads), else ValueError."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise ValueError("instruction: must be a non-empty string")
    try:
        instruction.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError(
            f"instruction: not valid Unicode text ({exc.reason} at character {exc.start})"
        ) from None
    return instruction
