"""DROID's RGB-only releases -> the episode store, with depth missing: what both readers share.

Two releases of DROID carry no depth and no camera calibration: LeRobot's port (LeRobotDataset
v3.0, ``fourdvla.data.lerobot_v3``) and the TFDS / RLDS release (``fourdvla.data.rlds``). Both are
converted with the paper's preprocessing (``fourdvla.data.trajectory.select``) into episodes whose
depth is all 0 (missing), so the model skips the spatial (3D) embedding for every patch of these
frames and learns from RGB alone.

Per episode the store gets, at the kept steps ``selection.steps``:

- ``actions``: ``selection.actions`` (base frame, metres and radians, gripper 0 open .. 1 closed);
- ``proprio``: (n, 7) float32, the end-effector pose (xyz m, extrinsic xyz Euler rad, robot base
  frame) then the gripper position;
- per camera (``exterior_1``, ``exterior_2``, ``wrist``): ``rgb`` resized to
  ``preprocessing.image_size``, ``depth`` all 0, ``K`` a placeholder pinhole of vertical field of
  view ``PLACEHOLDER_FOVY`` (never used: with no valid depth pixel nothing is back-projected) and
  ``cam_to_base`` the identity (also unused);
- ``metadata``: ``source``, ``calibration: "none"``, ``depth: "missing"``, ``action_rotation:
  "euler_xyz"``, the robot, the control rate and where the episode came from.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fourdvla.data.episode import Episode
from fourdvla.data.store import EpisodeStore
from fourdvla.data.trajectory import Preprocessing, Selection, Trajectory, select
from fourdvla.geometry import intrinsics_from_fov, resize_rgb

REPORT_FILE = "rgb_only_report.json"
PAPER_PREPROCESSING = Preprocessing()  # the paper's rules, the default (frozen)
ROBOT = "franka_panda"
# Placeholder vertical field of view (a ZED 2's nominal 70 degrees). Unused: depth is missing, so
# no pixel is ever lifted to 3D with this K.
PLACEHOLDER_FOVY = math.radians(70.0)


class SkipEpisode(ValueError):
    """An episode that cannot be converted; ``reason`` is a short category for the report."""

    def __init__(self, reason: str, detail: str | None = None):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def first_text(values: Iterable) -> str | None:
    """The first non-empty string (bytes decoded as UTF-8) of ``values``, stripped."""
    for value in values:
        if isinstance(value, bytes):
            value = value.decode("utf-8", errors="replace")
        if isinstance(value, str) and value.strip():
            return value.strip()
    return None


def select_or_skip(trajectory: Trajectory, preprocessing: Preprocessing) -> Selection:
    """The paper's rules on ``trajectory``; SkipEpisode when they drop it."""
    selection = select(trajectory, preprocessing)
    if selection.dropped is not None:
        raise SkipEpisode(selection.dropped)
    return selection


def rgb_only_episode(
    instruction: str,
    trajectory: Trajectory,
    selection: Selection,
    frames: dict[str, np.ndarray],
    preprocessing: Preprocessing,
    metadata: dict,
) -> Episode:
    """The stored episode: ``frames`` {camera: (n, H, W, 3) uint8} are the kept steps' images."""
    steps = selection.steps
    n = len(steps)
    cameras = {}
    for name, rgb in frames.items():
        if preprocessing.image_size is not None:
            rgb = resize_rgb(rgb, tuple(preprocessing.image_size))
        height, width = rgb.shape[1:3]
        K = intrinsics_from_fov(height, width, PLACEHOLDER_FOVY)
        cameras[name] = {
            "rgb": np.ascontiguousarray(rgb, dtype=np.uint8),
            "depth": np.zeros((n, height, width), np.float32),
            "K": np.repeat(K[None], n, axis=0),
            "cam_to_base": np.repeat(np.eye(4)[None], n, axis=0),
        }
    proprio = np.concatenate([trajectory.ee_pose[steps], trajectory.gripper[steps, None]], axis=1)
    metadata = {
        **metadata,
        "calibration": "none",
        "depth": "missing",
        "robot": ROBOT,
        # trajectory.delta_actions: R_target R_current^T as extrinsic xyz Euler angles
        "action_rotation": "euler_xyz",
        "placeholder_fovy_deg": math.degrees(PLACEHOLDER_FOVY),
        "stationary_removed": selection.stationary_removed,
        "downsampled_away": selection.downsampled_away,
    }
    return Episode(
        instruction=instruction,
        actions=selection.actions,
        cameras=cameras,
        timestamps=trajectory.timestamps[steps],
        proprio=proprio.astype(np.float32),
        metadata=metadata,
    )


# A conversion item: the episode's name and a function that builds it (or raises SkipEpisode).
Item = tuple[str, Callable[[], Episode]]


def convert_items(
    items: Iterable[Item],
    store_root: str | Path,
    preprocessing: Preprocessing,
    source: str,
    total: int | None,
    progress: bool,
) -> dict:
    """Write every item not yet in the store; a failing item is skipped with its reason.

    The report (also written to ``<store_root>/rgb_only_report.json``): ``written``,
    ``present`` (already in the store, not read again), ``skipped`` (counts); ``reasons``
    {reason: count}; ``stationary_removed`` and ``downsampled_away`` (frames the rules removed
    from the written episodes); ``dropped_too_long``; ``episodes``, one row per episode: name,
    status (written / present / skipped), reason, detail.
    """
    store = EpisodeStore(store_root, create=True)
    rows, written = [], []
    for name, build in tqdm(items, total=total, desc=source, unit="episode", disable=not progress):
        if name in store:
            rows.append({"name": name, "status": "present", "reason": None})
            continue
        try:
            episode = build()
            store.write(name, episode)
        except Exception as exc:  # noqa: BLE001 - a bad episode is reported, the rest goes on
            reason = exc.reason if isinstance(exc, SkipEpisode) else type(exc).__name__
            rows.append({"name": name, "status": "skipped", "reason": reason, "detail": str(exc)})
            continue
        rows.append({"name": name, "status": "written", "reason": None, "steps": len(episode)})
        written.append(episode.metadata)
    status = Counter(r["status"] for r in rows)
    reasons = Counter(r["reason"] for r in rows if r["status"] == "skipped")
    too_long = (
        f"more than {preprocessing.max_actions} actions"
        if preprocessing.max_actions is not None
        else None
    )
    report = {
        "source": source,
        "written": status["written"],
        "present": status["present"],
        "skipped": status["skipped"],
        "reasons": dict(reasons),
        "stationary_removed": sum(m["stationary_removed"] for m in written),
        "downsampled_away": sum(m["downsampled_away"] for m in written),
        "dropped_too_long": reasons.get(too_long, 0),
        "episodes": rows,
    }
    (Path(store_root) / REPORT_FILE).write_text(json.dumps(report, indent=2))
    return report
