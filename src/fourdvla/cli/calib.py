"""``fourdvla calib check | libero``: a calibration file against a stored episode; a LIBERO
scene's file for openpi's harness."""

from __future__ import annotations

import argparse
from pathlib import Path

from fourdvla.calibration import load_calibration, parse_calibration
from fourdvla.calibration_check import check_calibration, libero_cell, open_episode


def check_command(args: argparse.Namespace) -> int:
    """Project the end effector into every calibrated camera of an episode; print the errors."""
    calibration = load_calibration(args.cameras)
    with open_episode(args.episode_or_store, args.episode) as reader:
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


def libero_command(args: argparse.Namespace) -> int:
    """Write a LIBERO scene's calibration file for ``serve --adapter openpi-libero``."""
    import yaml  # the serve extra

    cell = libero_cell(args.suite, args.task, args.size)
    parse_calibration(cell)  # the checks the server applies
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(yaml.safe_dump(cell, sort_keys=False))
    print(f"wrote {out}: {', '.join(cell['cameras'])} of {args.suite} task {args.task}")
    return 0
