"""``fourdvla data info | libero-render | droid | rgb-only | verify``: episode stores and the
conversions into them."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal

import tyro

from fourdvla.cli.args import Workers, backend, names, recording
from fourdvla.data import lerobot_v3, rlds
from fourdvla.data.droid import DroidConversion, convert_droid
from fourdvla.data.lerobot_layout import load_layout
from fourdvla.data.libero import convert
from fourdvla.data.shards import is_sharded, read_manifest, verify
from fourdvla.data.store import EpisodeStore
from fourdvla.data.trajectory import Preprocessing

ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


@dataclass(frozen=True)
class InfoOptions:
    path: tyro.conf.Positional[str]
    """An episode store, or a sharded dataset."""
    json: bool = False
    """Print the summary as JSON."""


@dataclass(frozen=True)
class RenderOptions:
    files: tyro.conf.Positional[tuple[str, ...]]
    """LIBERO demo .hdf5 files, or folders of them."""
    out: str
    """The episode store to write into."""
    cameras: str = "agentview,robot0_eye_in_hand"
    """Comma-separated LIBERO cameras to render."""
    rig: str = "none"
    """MV-Bench views to add: none, train, test, all, or azimuths like 0,15."""
    height: int = 128
    """Image height, pixels."""
    width: int = 128
    """Image width, pixels."""
    workers: int = 1
    """Simulator processes (0: this one)."""
    keep_failed: bool = False
    """Keep demos whose replay fails the task."""
    pool: Annotated[Workers, tyro.conf.arg(name="")] = field(default_factory=Workers)


@dataclass(frozen=True)
class Preprocessed:
    """The paper's DROID preprocessing, shared by the conversions."""

    size: str = "448x252"
    """WxH the frames are resized to, or native."""
    keep_stationary: bool = False
    """Keep stationary frames (the paper removes them)."""
    max_actions: int = 600
    """Drop longer trajectories (0: keep all)."""
    downsample_to: int = 100
    """Actions per trajectory after downsampling (0: all)."""


@dataclass(frozen=True)
class DroidOptions(Preprocessed):
    root: tyro.conf.Positional[str] = ""
    """DROID's raw release, or any folder of raw episodes."""
    out: str = ""
    """The sharded dataset folder to write."""
    calibration: str = ""
    """Folder with cam2base_extrinsics.json / cam2base_extrinsic_superset.json / intrinsics.json."""
    cameras: str = "exterior_1,exterior_2,wrist"
    """Comma-separated cameras to convert."""
    depth: Literal["auto", "stereo", "array"] = "auto"
    """Depth from the stereo pair (SGBM), from stored arrays, or whichever the episode has."""
    workers: int = 1
    """Conversion processes."""
    episodes_per_shard: int = 64
    """Episodes per shard."""
    limit: int = 0
    """Convert only the first N episodes (0: all)."""
    include_failures: bool = False
    """Convert failed demonstrations too (the paper pretrains on successes only)."""
    pool: Annotated[Workers, tyro.conf.arg(name="")] = field(default_factory=Workers)


@dataclass(frozen=True)
class RgbOnlyOptions(Preprocessed):
    format: tyro.conf.Positional[Literal["lerobot", "rlds"]] = "lerobot"
    """LeRobotDataset v3, or RLDS tfrecords."""
    path: tyro.conf.Positional[str] = ""
    """The LeRobot dataset's folder or Hub dataset id, or a folder / file of RLDS tfrecords."""
    out: str = ""
    """The episode store to write into."""
    layout: str = "droid"
    """LeRobot: what to read and what it means: droid, libero, or a YAML file of LeRobotLayout
    fields (docs/data-format.md)."""
    cameras: str = ""
    """LeRobot: the serve --cameras file calibrating the store's cameras."""
    revision: str = ""
    """LeRobot: the Hub dataset's revision when the path is a dataset id."""
    cache_dir: str = ""
    """LeRobot: huggingface_hub's cache folder (default: its own)."""
    include_failures: bool = False
    """RLDS: convert failed demonstrations too (the paper pretrains on successes only)."""


@dataclass(frozen=True)
class VerifyOptions:
    path: tyro.conf.Positional[str]
    """A sharded dataset."""


def info_command(args: InfoOptions) -> int:
    """Summarise an episode store (or a sharded dataset's manifest)."""
    if is_sharded(args.path):
        manifest = read_manifest(args.path)
        summary = {k: manifest[k] for k in ("complete", "episodes", "steps", "bytes")}
        summary["shards"] = len(manifest["shards"])
        summary["incomplete_shards"] = sum(not s["complete"] for s in manifest["shards"])
        if args.json:
            print(json.dumps(summary, indent=2))
            return 0
        print(
            f"sharded dataset {args.path}: {summary['episodes']} episodes, {summary['steps']} "
            f"steps in {summary['shards']} shards ({summary['incomplete_shards']} incomplete), "
            f"{summary['bytes'] / 1e6:.1f} MB on disk"
        )
        return 0
    info = EpisodeStore(args.path).info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    _print_store(info)
    return 0


def _print_store(info: dict) -> None:
    print(
        f"store {info['root']}: {info['episodes']} episodes, {info['steps']} steps, "
        f"{info['bytes'] / 1e6:.1f} MB on disk"
    )
    for camera, sizes in info["cameras"].items():
        print(f"  camera {camera}: " + ", ".join(f"{h}x{w}" for h, w in sizes))
    for name, reason in info["skipped"].items():  # not counted above
        print(f"  skipped {name}: {reason}")
    if "actions" in info:
        print(f"  {'action':<8} {'min':>9} {'q01':>9} {'q99':>9} {'max':>9}")
        a = info["actions"]
        for i, name in enumerate(ACTION_NAMES):
            print(
                f"  {name:<8} {a['min'][i]:>9.4f} {a['q01'][i]:>9.4f} {a['q99'][i]:>9.4f} "
                f"{a['max'][i]:>9.4f}"
            )


def libero_render_command(args: RenderOptions) -> int:
    """Re-render LIBERO demo files with depth and calibration into an episode store."""
    paths = []
    for item in args.files:
        p = Path(item)
        if not p.exists():
            raise ValueError(f"files: {p} does not exist")
        paths += sorted(p.glob("*.hdf5")) if p.is_dir() else [p]
    if not paths:
        raise ValueError("files: no LIBERO demo files given")
    report = convert(
        paths, args.out, workers=args.workers, backend=backend(args), **recording(args)
    )
    print(
        f"written {report['written']} episodes, {report['present']} already present, "
        f"dropped {report['dropped']} demos; removed {report['noops_removed']} no-op steps"
    )
    for reason, count in report["drop_reasons"].items():
        print(f"  dropped {count}: {reason}")
    (Path(args.out) / "libero_render_report.json").write_text(json.dumps(report, indent=2))
    return 0 if report["written"] or report["present"] else 1  # nothing usable came out


def _preprocessing(args: Preprocessed) -> Preprocessing:
    size = None if args.size == "native" else tuple(int(v) for v in args.size.split("x"))[::-1]
    return Preprocessing(
        image_size=size,
        remove_stationary=not args.keep_stationary,
        max_actions=args.max_actions or None,
        downsample_to=args.downsample_to or None,
    )


def droid_command(args: DroidOptions) -> int:
    """Convert DROID's raw release (stereo -> depth, calibration) into a sharded dataset."""
    if not args.root or not args.out:
        raise ValueError("root and --out: both are needed")
    config = DroidConversion(
        preprocessing=_preprocessing(args),
        cameras=names(args.cameras),
        depth=args.depth,
        successes_only=not args.include_failures,
    )
    report = convert_droid(
        args.root,
        args.out,
        config,
        calibration=args.calibration or None,
        workers=args.workers,
        episodes_per_shard=args.episodes_per_shard,
        limit=args.limit or None,
        backend=backend(args),
    )
    print(
        f"written {report['written']} episodes, {report['present']} already present, "
        f"skipped {report['skipped']}; removed {report['stationary_removed']} stationary frames "
        f"and {report['downsampled_away']} by downsampling"
    )
    for reason, count in sorted(report["reasons"].items(), key=lambda kv: -kv[1]):
        print(f"  skipped {count}: {reason}")
    print(f"report: {args.out}/conversion_report.json, manifest: {args.out}/manifest.json")
    return 0 if report["complete"] else 1


def rgb_only_command(args: RgbOnlyOptions) -> int:
    """Convert a LeRobotDataset v3 (as its layout reads it) or an RLDS release."""
    if not args.path or not args.out:
        raise ValueError("path and --out: both are needed")
    if args.format == "lerobot":
        layout = load_layout(args.layout)
        if args.cameras:
            layout = replace(layout, calibration=args.cameras)
        report = lerobot_v3.convert_lerobot_v3(
            args.path,
            args.out,
            # A layout with its own actions takes only the size of these; DROID's, all.
            _preprocessing(args),
            layout,
            revision=args.revision or None,
            cache_dir=args.cache_dir or None,
        )
    else:
        report = rlds.convert_rlds(
            [args.path], args.out, _preprocessing(args), successes_only=not args.include_failures
        )
    print(
        f"written {report['written']} episodes, {report['present']} already present, "
        f"skipped {report['skipped']}"
    )
    for reason, count in report["reasons"].items():
        print(f"  skipped {count}: {reason}")
    return 0


def verify_command(args: VerifyOptions) -> int:
    """Recompute a sharded dataset's checksums."""
    problems = verify(args.path)
    manifest = read_manifest(args.path)
    for problem in problems:
        print(problem)
    print(
        f"{manifest['episodes']} episodes in {len(manifest['shards'])} shards: "
        + ("all checksums match" if not problems else f"{len(problems)} problems")
    )
    return 1 if problems else 0
