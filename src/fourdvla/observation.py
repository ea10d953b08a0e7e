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
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from fourdvla.geometry import rigidity_error

RIGID_TOLERANCE = 1e-3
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
            [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (hence invertible,
            det K = fx fy).
        cam_to_base: (4, 4) camera-to-robot-base transform, or (steps, 4, 4): finite and rigid
            within ``RIGID_TOLERANCE`` (``geometry.rigidity_error``) in every step.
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
    pose = _finite(cam_to_base, fields[1], (*lead, 4, 4))
    error = max(rigidity_error(p) for p in pose.reshape(-1, 4, 4))
    if error > RIGID_TOLERANCE:
        raise ValueError(
            f"{fields[1]}: not a rigid transform (rotation not orthonormal with det +1, or last"
            f" row not [0, 0, 0, 1]; error {error:.2g})"
        )
    return K, pose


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
    if not isinstance(instruction, str) or not instruction.strip():
        raise ValueError("instruction: must be a non-empty string")
    required_cameras = list(required_cameras)  # may be a one-pass iterator
    cameras = observation.get("cameras")
    if not isinstance(cameras, dict) or not cameras:
        raise ValueError("cameras: must be a non-empty dict of camera name -> camera")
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
        if not np.isfinite(state).all():
            raise ValueError("state: must be finite")
        out["state"] = state.astype(np.float32)
    return out
