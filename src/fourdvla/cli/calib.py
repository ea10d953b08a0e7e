"""``fourdvla calib check | libero``: a calibration file against a stored episode; a LIBERO
scene's file for openpi's harness."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from fourdvla.calibration import load_calibration, parse_calibration
from fourdvla.calibration_check import check_calibration, libero_cell, open_episode


@dataclass(frozen=True)
class CheckOptions:
    episode_or_store: tyro.conf.Positional[str]
    """An episode .h5 file, or an episode store."""
    cameras: str
    """The calibration file (YAML or JSON: docs/serving.md)."""
    episode: str = ""
    """Which episode of a store (default: the first)."""
    out: str = ""
    """Where the overlays, video, cloud and report go (default outputs/calib_check/<episode>)."""


@dataclass(frozen=True)
class LiberoCamerasOptions:
    suite: str = "libero_spatial"
    """The LIBERO suite whose scene is calibrated."""
    task: int = 0
    """Task index in the suite."""
    size: int = 256
    """The harness's render size, pixels."""
    out: str = "libero_cams.yaml"
    """The calibration file to write."""


def check_command(args: CheckOptions) -> int:
    """Project the end effector into every calibrated camera of an episode; print the errors."""
    calibration = load_calibration(args.cameras)
    with open_episode(args.episode_or_store, args.episode or None) as reader:
        out = Path(args.out) if args.out else Path("outputs/calib_check") / reader.path.stem
        report = check_calibration(calibration, reader, out)
    truth = (
        "against the simulator's truth"
        if report["truth"]
        else "(no truth: not a simulator episode)"
    )
    print(f"{report['episode']}: {report['steps']} steps, end effector projected {truth}")
    for name, camera in report["cameras"].items():
        line = f"  {name:<20} in view {100 * camera['in_view_fraction']:5.1f}% of the steps"
        if report["truth"]:
            line += (
                f"; reprojection error mean {camera['error_px']['mean']:.2f} px, max "
                f"{camera['error_px']['max']:.2f} px; camera position off by "
                f"{camera['position_error_m']['mean']:.4f} m, orientation by "
                f"{camera['rotation_error_deg']['mean']:.3f} deg"
            )
        print(line)
    if report["not_calibrated"]:
        print(f"  not in the file: {', '.join(report['not_calibrated'])}")
    print(f"wrote {', '.join(report['outputs'])} to {out}")
    return 0


def libero_command(args: LiberoCamerasOptions) -> int:
    """Write a LIBERO scene's calibration file for ``serve --adapter openpi-libero``."""
    import yaml  # the serve extra

    cell = libero_cell(args.suite, args.task, args.size)
    parse_calibration(cell)  # the checks the server applies
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(yaml.safe_dump(cell, sort_keys=False))
    print(f"wrote {out}: {', '.join(cell['cameras'])} of {args.suite} task {args.task}")
    return 0
