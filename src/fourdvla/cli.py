"""The ``fourdvla`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

DTYPES = {"float32": "float32", "bfloat16": "bfloat16"}


def _smoke(args: argparse.Namespace) -> int:
    """A short end-to-end run of the streaming policy on synthetic calibrated RGB-D input."""
    import numpy as np
    import torch

    from fourdvla.model import FourDVLA
    from fourdvla.policy import FourDVLAPolicy
    from fourdvla.synthetic import synthetic_episode

    if args.steps < 1:
        raise ValueError(f"steps: must be >= 1, got {args.steps}")
    if args.json and not Path(args.json).resolve().parent.is_dir():  # before the run, not after
        raise ValueError(f"json: the folder of {args.json} does not exist")
    views = tuple(v for v in args.views.split(",") if v)
    start = time.perf_counter()
    model = FourDVLA.from_preset(
        args.preset,
        dtype=getattr(torch, args.dtype),
        views=views,
        window=args.window,
        num_frames=args.num_frames,
    )
    build_s = time.perf_counter() - start
    episode = synthetic_episode(steps=args.steps, size=(args.height, args.width), views=views)
    policy = FourDVLAPolicy(model)
    print(
        f"model {args.preset} ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params, "
        f"{args.dtype}) built in {build_s:.2f} s; views {', '.join(views)}; window "
        f"{args.window}, frames {args.num_frames}; input {args.height}x{args.width} RGB-D"
    )
    header = "action [dx dy dz droll dpitch dyaw gripper]"
    print(f"{'step':>4}  {'ms':>7}  {'history offsets':<18} {header}")
    latencies, actions = [], []
    for t, observation in enumerate(episode):
        tick = time.perf_counter()
        action = policy.step(observation)
        latencies.append((time.perf_counter() - tick) * 1e3)
        actions.append(action.tolist())
        offsets = ",".join(map(str, policy.last_offsets[1:])) or "-"
        print(f"{t:>4}  {latencies[-1]:7.1f}  {offsets:<18} {np.array2string(action, precision=3)}")
    summary = {
        "preset": args.preset,
        "steps": args.steps,
        "build_s": round(build_s, 3),
        "first_step_ms": round(latencies[0], 2),
        "median_step_ms": round(float(np.median(latencies[1:] or latencies)), 2),
        "actions": actions,
    }
    print(
        f"median step {summary['median_step_ms']:.1f} ms (first step {latencies[0]:.1f} ms); "
        f"all actions finite: {bool(np.isfinite(actions).all())}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
        print(f"wrote {args.json}")
    return 0 if np.isfinite(actions).all() else 1


def parse_indices(text: str) -> list[int]:
    """ "0-9,12" -> [0, 1, ..., 9, 12]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        low, _, high = part.partition("-")
        try:
            out += list(range(int(low), int(high or low) + 1))
        except ValueError:
            raise ValueError(f"indices: cannot read {text!r}; use e.g. 0-9,12") from None
    return out


def _rig_azimuths(text: str) -> tuple[int, ...]:
    from fourdvla.sim.cameras import TEST_AZIMUTHS, TRAIN_AZIMUTHS

    named = {
        "none": (),
        "train": TRAIN_AZIMUTHS,
        "test": tuple(TEST_AZIMUTHS),
        "all": (*TRAIN_AZIMUTHS, *TEST_AZIMUTHS),
    }
    return tuple(named[text]) if text in named else tuple(parse_indices(text))


def _sim_rig(args: argparse.Namespace) -> int:
    """Render every MV-Bench view with the robot base axes into one picture."""
    from fourdvla.sim import LiberoEnv
    from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG, TEST_AZIMUTHS
    from fourdvla.sim.rig import contact_sheet

    specs = LIBERO_TABLETOP_RIG.cameras()
    env = LiberoEnv(
        args.suite,
        args.task,
        cameras=[s.name for s in specs],
        extra_cameras=specs,
        height=args.size,
        width=args.size,
        hard_reset=False,
    )
    env.reset(args.init_state, render=False)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    visibility = contact_sheet(env, out)
    print(f"{'view':<8} {'role':<18} {'position (world, m)':<26} workspace visible")
    report = []
    for spec in specs:
        azimuth = int(spec.name[3:])
        role = f"test (+{TEST_AZIMUTHS[azimuth]} deg)" if azimuth in TEST_AZIMUTHS else "train"
        position = ", ".join(f"{v:.3f}" for v in spec.position)
        print(f"{spec.name:<8} {role:<18} ({position})  {visibility[spec.name]:.0%}")
        report.append(
            {
                "name": spec.name,
                "azimuth_deg": azimuth,
                "role": role,
                "position": list(spec.position),
                "target": list(spec.target),
                "fovy_deg": spec.fovy,
                "workspace_visible": visibility[spec.name],
            }
        )
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    env.close()
    return 0


def record_summary(results: list[dict]) -> str:
    """One line for ``record_all``'s rows; failed expert rollouts are dropped, not recorded."""
    count = Counter(r["status"] for r in results)
    successes = sum(r["success"] for r in results if r["status"] == "written")
    return (
        f"recorded {count['written']} episodes ({successes} successful), dropped "
        f"{count['skipped']} failed expert rollouts, skipped {count['present']} already present, "
        f"{count['failed']} failed"
    )


def record_jobs(args: argparse.Namespace) -> list:
    """The ``RecordJob`` of every episode ``sim record``'s arguments ask for."""
    from fourdvla.data.libero import RecordJob
    from fourdvla.data.store import EpisodeStore

    cameras = tuple(c for c in args.cameras.split(",") if c)
    replay = EpisodeStore(args.replay) if args.replay else None
    jobs = []
    for task in parse_indices(args.tasks):
        for init_state in parse_indices(args.init_states):
            job = RecordJob(
                args.suite,
                task,
                init_state,
                out=args.out,
                cameras=cameras,
                rig=_rig_azimuths(args.rig),
                height=args.height,
                width=args.width,
                seed=args.seed,
                keep_failed=args.keep_failed,
            )
            if args.replay:
                if job.name not in replay:
                    raise ValueError(f"replay: {args.replay} has no episode {job.name}")
                with replay.open(job.name) as reader:
                    job = RecordJob(**{**job.__dict__, "actions": reader.actions})
            jobs.append(job)
    return jobs


def _sim_record(args: argparse.Namespace) -> int:
    """Record scripted-expert (or replayed) episodes with calibrated RGB-D."""
    from fourdvla.data.libero import record_all

    results = record_all(record_jobs(args), workers=args.workers)
    print(record_summary(results))
    errors = [r for r in results if r["status"] == "failed"]
    for r in errors:
        print(f"  {r['name']}: {r['reason']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "record_report.json").write_text(json.dumps(results, indent=2))
    return 1 if errors else 0


def _data_info(args: argparse.Namespace) -> int:
    """Summarise an episode store (or a sharded dataset's manifest)."""
    from fourdvla.data.shards import is_sharded, read_manifest
    from fourdvla.data.store import EpisodeStore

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
    print(
        f"store {info['root']}: {info['episodes']} episodes, {info['steps']} steps, "
        f"{info['bytes'] / 1e6:.1f} MB on disk"
    )
    for camera, sizes in info["cameras"].items():
        print(f"  camera {camera}: " + ", ".join(f"{h}x{w}" for h, w in sizes))
    if "actions" in info:
        names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
        print(f"  {'action':<8} {'min':>9} {'q01':>9} {'q99':>9} {'max':>9}")
        a = info["actions"]
        for i, name in enumerate(names):
            print(
                f"  {name:<8} {a['min'][i]:>9.4f} {a['q01'][i]:>9.4f} {a['q99'][i]:>9.4f} "
                f"{a['max'][i]:>9.4f}"
            )
    return 0


def _data_libero_render(args: argparse.Namespace) -> int:
    """Re-render LIBERO demo files with depth and calibration into an episode store."""
    from fourdvla.data.libero import convert

    paths = []
    for item in args.files:
        p = Path(item)
        if not p.exists():
            raise ValueError(f"files: {p} does not exist")
        paths += sorted(p.glob("*.hdf5")) if p.is_dir() else [p]
    if not paths:
        raise ValueError("files: no LIBERO demo files given")
    report = convert(
        paths,
        args.out,
        cameras=tuple(c for c in args.cameras.split(",") if c),
        rig=_rig_azimuths(args.rig),
        height=args.height,
        width=args.width,
        workers=args.workers,
        keep_failed=args.keep_failed,
    )
    print(
        f"written {report['written']} episodes, {report['present']} already present, "
        f"dropped {report['dropped']} demos; removed {report['noops_removed']} no-op steps"
    )
    for reason, count in report["drop_reasons"].items():
        print(f"  dropped {count}: {reason}")
    (Path(args.out) / "libero_render_report.json").write_text(json.dumps(report, indent=2))
    return 0 if report["written"] or report["present"] else 1  # nothing usable came out


def _preprocessing(args: argparse.Namespace):
    from fourdvla.data.trajectory import Preprocessing

    size = None if args.size == "native" else tuple(int(v) for v in args.size.split("x"))[::-1]
    return Preprocessing(
        image_size=size,
        remove_stationary=not args.keep_stationary,
        max_actions=args.max_actions or None,
        downsample_to=args.downsample_to or None,
    )


def _print_conversion(report: dict) -> None:
    print(
        f"written {report['written']} episodes, {report['present']} already present, "
        f"skipped {report['skipped']}; removed {report['stationary_removed']} stationary frames "
        f"and {report['downsampled_away']} by downsampling"
    )
    for reason, count in sorted(report["reasons"].items(), key=lambda kv: -kv[1]):
        print(f"  skipped {count}: {reason}")


def _data_droid(args: argparse.Namespace) -> int:
    """Convert DROID's raw release (stereo -> depth, calibration) into a sharded dataset."""
    from fourdvla.data.droid import DroidConversion, convert_droid

    config = DroidConversion(
        preprocessing=_preprocessing(args),
        cameras=tuple(c for c in args.cameras.split(",") if c),
        depth=args.depth,
        successes_only=not args.include_failures,
    )
    report = convert_droid(
        args.root,
        args.out,
        config,
        calibration=args.calibration,
        workers=args.workers,
        episodes_per_shard=args.episodes_per_shard,
        limit=args.limit,
    )
    _print_conversion(report)
    print(f"report: {args.out}/conversion_report.json, manifest: {args.out}/manifest.json")
    return 0 if report["complete"] else 1


def _data_rgb_only(args: argparse.Namespace) -> int:
    """Convert an RGB-only release (LeRobotDataset v3 or RLDS) with depth missing."""
    from fourdvla.data import lerobot_v3, rlds

    if args.format == "lerobot":
        report = lerobot_v3.convert_lerobot_v3(args.path, args.out, _preprocessing(args))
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


def _data_verify(args: argparse.Namespace) -> int:
    """Recompute a sharded dataset's checksums."""
    from fourdvla.data.shards import read_manifest, verify

    problems = verify(args.path)
    manifest = read_manifest(args.path)
    for problem in problems:
        print(problem)
    print(
        f"{manifest['episodes']} episodes in {len(manifest['shards'])} shards: "
        + ("all checksums match" if not problems else f"{len(problems)} problems")
    )
    return 1 if problems else 0


def _train(args: argparse.Namespace) -> int:
    """Train a recipe on an episode store."""
    from fourdvla.train import get_recipe, train

    recipe = get_recipe(args.recipe).override(args.set or [])
    summary = train(recipe, args.data, args.out, resume=args.resume, wandb=args.wandb)
    print(f"trained {summary['steps']} steps; model in {summary['model']}")
    for name, reason in summary["skipped_episodes"]:
        print(f"  skipped episode {name}: {reason}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    """Closed-loop evaluation of a checkpoint in LIBERO or MV-Bench."""
    from fourdvla.eval import evaluate_libero, evaluate_mvbench
    from fourdvla.eval.report import azimuth_table

    common = {
        "init_states": parse_indices(args.init_states),
        "seeds": parse_indices(args.seeds),
        "workers": args.workers,
        "height": args.size,
        "width": args.size,
        "hard_reset": not args.soft_reset,
        "max_steps": args.max_steps,
        "execute": args.execute,
        "tasks": parse_indices(args.tasks) if args.tasks else None,
    }
    if args.benchmark == "libero":
        if args.views:
            raise ValueError("views: MV-Bench azimuths; `eval libero` uses the model's own views")
        info = evaluate_libero(args.checkpoint, args.out, suite=args.suite, **common)
    else:
        if args.suite != "libero_spatial":
            raise ValueError("suite: MV-Bench is libero_spatial seen from the rig")
        azimuths = _rig_azimuths(args.views) if args.views else None
        info = evaluate_mvbench(args.checkpoint, args.out, azimuths=azimuths, **common)
    print(f"{'group':<16} {'task':>4} {'success %':>10} {'seeds mean +- std':>20}")
    for task in info["per_task"]:
        m = task["metrics"]
        print(
            f"{task['task_group']:<16} {task['task_id']:>4} {m['pc_success']:>10.1f} "
            f"{m['pc_success_mean']:>12.1f} +- {m['pc_success_std']:.1f}"
        )
    o = info["overall"]
    print(
        f"overall: {o['pc_success']:.1f}% of {o['n_episodes']} episodes "
        f"({o['pc_success_mean']:.1f} +- {o['pc_success_std']:.1f} over seeds); "
        f"{len(o['errors'])} crashed; {args.out}/eval_info.json"
    )
    if args.benchmark == "mvbench":
        print(azimuth_table(info))
    if not o["complete"]:
        print(
            f"incomplete: {o['n_missing']} episodes did not run; the same command runs them",
            file=sys.stderr,
        )
        for error in o["worker_errors"]:
            print(f"  {error}", file=sys.stderr)
        return 1
    return 0


def _demo(args: argparse.Namespace) -> int:
    """Scripted demonstrations -> train the tiny 4D-VLA -> closed-loop success, on this CPU."""
    from fourdvla.demo import DemoSettings, run_demo

    changes = {"workers": args.workers, "spatial": not args.no_spatial}
    if args.out:  # else the default folder of a full or a quick run
        changes["out"] = args.out
    settings = DemoSettings.quick(**changes) if args.quick else DemoSettings(**changes)
    results = run_demo(settings)
    t = results["timings_s"]
    print(
        f"demo: {results['demonstrations']} demonstrations, held-out success "
        f"{results['successes']}/{results['episodes']} = {results['pc_success']:.0f}% "
        f"(record {t['record_s']:.0f} s, train {t['train_s']:.0f} s, eval {t['eval_s']:.0f} s)"
    )
    print(f"report: {settings.out}/report")
    return 0


def _experiment(args: argparse.Namespace) -> int:
    """The paper's spatial experiments, resumable run by run (``fourdvla.experiments``)."""
    from fourdvla import experiments  # the sim and train extras

    quick = "-quick" if args.quick else ""
    if args.name == "chaos":
        protocol = experiments.ChaosProtocol.quick() if args.quick else experiments.ChaosProtocol()
        run = experiments.run_chaos
    else:
        protocol = (
            experiments.MVBenchProtocol.quick() if args.quick else experiments.MVBenchProtocol()
        )
        run = experiments.run_mvbench
    results = args.results or f"benchmarks/results/{args.name}{quick}"
    out = args.out or f"outputs/experiments/spatial{quick}"
    summary = run(protocol, out, results, workers=args.workers)
    table = Path(results) / "table.md"
    print(table.read_text(), end="")
    print(f"results: {results} ({'complete' if summary['complete'] else 'incomplete'})")
    return 0


def _serve(args: argparse.Namespace) -> int:
    """Serve a checkpoint over websocket (openpi protocol) and HTTP."""
    import os

    import torch

    from fourdvla.model import FourDVLA
    from fourdvla.serve.server import ServeConfig, serve

    config = ServeConfig(
        host=args.host,
        port=args.port,
        api_key=args.api_key or os.environ.get("FOURDVLA_API_KEY"),
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_message_bytes=args.max_message_mb << 20,
        max_image_side=args.max_image_side,
    )
    dtype = getattr(torch, args.dtype) if args.dtype else None
    serve(
        lambda: FourDVLA.from_pretrained(args.checkpoint, dtype=dtype, device=args.device), config
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fourdvla", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    smoke = commands.add_parser(
        "smoke", help="run the policy end to end on synthetic RGB-D and print actions and timings"
    )
    smoke.add_argument("--preset", default="tiny", help="model preset (default: tiny)")
    smoke.add_argument("--steps", type=int, default=12)
    smoke.add_argument("--views", default="agentview,wrist", help="comma-separated camera names")
    smoke.add_argument("--window", type=int, default=20, help="temporal window n")
    smoke.add_argument("--num-frames", type=int, default=6, help="frames kept k, current included")
    smoke.add_argument("--height", type=int, default=240)
    smoke.add_argument("--width", type=int, default=320)
    smoke.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    smoke.add_argument("--json", help="also write the results to this JSON file")
    smoke.set_defaults(run=_smoke)

    sim = commands.add_parser("sim", help="LIBERO with calibrated RGB-D (needs the sim extra)")
    sim_commands = sim.add_subparsers(dest="sim_command", required=True)
    rig = sim_commands.add_parser("rig", help="contact sheet of the MV-Bench camera rig")
    rig.add_argument("--suite", default="libero_spatial")
    rig.add_argument("--task", type=int, default=0)
    rig.add_argument("--init-state", type=int, default=0)
    rig.add_argument("--size", type=int, default=192, help="image height = width, pixels")
    rig.add_argument("--out", default="outputs/mvbench_rig.png")
    rig.set_defaults(run=_sim_rig)

    rec = sim_commands.add_parser("record", help="record expert or replayed episodes")
    rec.add_argument("--suite", default="libero_spatial")
    rec.add_argument("--tasks", default="0-9", help="task indices, e.g. 0-9 or 0,3")
    rec.add_argument("--init-states", default="0-49", help="init state indices, e.g. 0-49")
    rec.add_argument("--cameras", default="agentview,robot0_eye_in_hand")
    rec.add_argument(
        "--rig",
        default="none",
        help="MV-Bench views to add: none, train, test, all or azimuths like 0,15",
    )
    rec.add_argument("--height", type=int, default=128)
    rec.add_argument("--width", type=int, default=128)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--workers", type=int, default=1)
    rec.add_argument("--replay", help="episode store whose episodes' actions to replay")
    rec.add_argument(
        "--keep-failed", action="store_true", help="also store expert rollouts that fail the task"
    )
    rec.add_argument("--out", default="outputs/episodes", help="episode store to write into")
    rec.set_defaults(run=_sim_record)

    data = commands.add_parser("data", help="episode stores and conversions")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    info = data_commands.add_parser("info", help="summarise an episode store")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(run=_data_info)

    render = data_commands.add_parser(
        "libero-render", help="re-render LIBERO demo HDF5 files with RGB-D and calibration"
    )
    render.add_argument("files", nargs="+", help="demo .hdf5 files or folders of them")
    render.add_argument("--out", required=True, help="episode store to write into")
    render.add_argument("--cameras", default="agentview,robot0_eye_in_hand")
    render.add_argument(
        "--rig", default="none", help="MV-Bench views to add: none, train, test, all or azimuths"
    )
    render.add_argument("--height", type=int, default=128)
    render.add_argument("--width", type=int, default=128)
    render.add_argument("--workers", type=int, default=1)
    render.add_argument(
        "--keep-failed", action="store_true", help="keep demos whose replay fails the task"
    )
    render.set_defaults(run=_data_libero_render)

    def preprocessing_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--size", default="448x252", help="WxH frames are resized to, or native")
        p.add_argument("--keep-stationary", action="store_true", help="keep stationary frames")
        p.add_argument("--max-actions", type=int, default=600, help="drop longer (0: keep all)")
        p.add_argument(
            "--downsample-to", type=int, default=100, help="actions per trajectory (0: all)"
        )

    droid = data_commands.add_parser(
        "droid", help="convert DROID's raw release: stereo depth, calibration, preprocessing"
    )
    droid.add_argument("root", help="the raw release (or any folder of raw episodes)")
    droid.add_argument("--out", required=True, help="sharded dataset folder to write")
    droid.add_argument(
        "--calibration",
        help="folder with cam2base_extrinsics.json / cam2base_extrinsic_superset.json / "
        "intrinsics.json",
    )
    droid.add_argument("--cameras", default="exterior_1,exterior_2,wrist")
    droid.add_argument("--depth", choices=("auto", "stereo", "array"), default="auto")
    droid.add_argument("--workers", type=int, default=1)
    droid.add_argument("--episodes-per-shard", type=int, default=64)
    droid.add_argument("--limit", type=int, help="convert only the first N episodes")
    droid.add_argument(
        "--include-failures",
        action="store_true",
        help="convert failed demonstrations too (the paper pretrains on successes only)",
    )
    preprocessing_options(droid)
    droid.set_defaults(run=_data_droid)

    rgb = data_commands.add_parser(
        "rgb-only", help="convert LeRobotDataset v3 or RLDS DROID releases (no depth)"
    )
    rgb.add_argument("format", choices=("lerobot", "rlds"))
    rgb.add_argument("path", help="LeRobot dataset root, or a folder / file of RLDS tfrecords")
    rgb.add_argument("--out", required=True, help="episode store to write into")
    rgb.add_argument(
        "--include-failures",
        action="store_true",
        help="RLDS: convert failed demonstrations too (the paper pretrains on successes only)",
    )
    preprocessing_options(rgb)
    rgb.set_defaults(run=_data_rgb_only)

    ver = data_commands.add_parser("verify", help="check a sharded dataset's checksums")
    ver.add_argument("path")
    ver.set_defaults(run=_data_verify)

    tr = commands.add_parser("train", help="train a 4D-VLA recipe on an episode store")
    tr.add_argument("--recipe", required=True, help="droid-pretrain, libero-finetune or demo-cpu")
    tr.add_argument("--data", required=True, help="episode store")
    tr.add_argument("--out", required=True, help="run folder (checkpoints, logs, final model)")
    tr.add_argument(
        "--set",
        nargs="*",
        metavar="KEY=VALUE",
        help="override recipe fields, or model.<field> for the model config",
    )
    tr.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    tr.add_argument("--wandb", action="store_true", help="also log to Weights & Biases")
    tr.set_defaults(run=_train)

    ev = commands.add_parser("eval", help="closed-loop evaluation (needs the sim extra)")
    ev.add_argument("benchmark", choices=["libero", "mvbench"])
    ev.add_argument("checkpoint", help="a from_pretrained folder (a run's model/ or checkpoint)")
    ev.add_argument("--out", required=True, help="results folder (resumes if it has results)")
    ev.add_argument("--suite", default="libero_spatial")
    ev.add_argument("--tasks", default="", help="task indices (default: all)")
    ev.add_argument("--init-states", default="0-49")
    ev.add_argument("--seeds", default="0-2")
    ev.add_argument("--views", default="", help="MV-Bench azimuths: train, test, all or a list")
    ev.add_argument("--workers", type=int, default=1)
    ev.add_argument("--size", type=int, default=256, help="render size in pixels")
    ev.add_argument("--max-steps", type=int, default=0, help="0: the suite's limit")
    ev.add_argument(
        "--execute",
        type=int,
        default=1,
        help="actions of each predicted chunk to execute before re-planning (1..chunk)",
    )
    ev.add_argument(
        "--soft-reset",
        action="store_true",
        help="reset in place (fast) instead of the protocol's hard reset",
    )
    ev.set_defaults(run=_eval)

    demo = commands.add_parser("demo", help="record, train and evaluate a tiny 4D-VLA on CPU")
    demo.add_argument("--quick", action="store_true", help="a smoke run of a few minutes")
    demo.add_argument(
        "--out", help="default outputs/demo, or outputs/demo-quick with --quick (kept apart)"
    )
    demo.add_argument("--workers", type=int, default=2)
    demo.add_argument("--no-spatial", action="store_true", help="without the 3D embedding")
    demo.set_defaults(run=_demo)

    exp = commands.add_parser(
        "experiment", help="the paper's spatial experiments: coordinate chaos, MV-Bench"
    )
    exp.add_argument("name", choices=("chaos", "mvbench"))
    exp.add_argument("--out", default="", help="recordings, runs and evaluations")
    exp.add_argument("--results", default="", help="one JSON per finished run, then the summary")
    exp.add_argument("--workers", type=int, default=2, help="simulator processes")
    exp.add_argument("--quick", action="store_true", help="a smoke run of a few minutes")
    exp.set_defaults(run=_experiment)

    sv = commands.add_parser("serve", help="serve a checkpoint to robots (websocket + HTTP)")
    sv.add_argument("checkpoint")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument(
        "--api-key", help="required to bind a non-loopback address (or set FOURDVLA_API_KEY)"
    )
    sv.add_argument("--max-batch", type=int, default=8)
    sv.add_argument("--max-wait-ms", type=float, default=5.0)
    sv.add_argument("--max-message-mb", type=int, default=32)
    sv.add_argument("--max-image-side", type=int, default=2048)
    sv.add_argument("--device", default=None, help="e.g. cuda (default: where it loads)")
    sv.add_argument("--dtype", choices=["float32", "bfloat16"], default=None)
    sv.set_defaults(run=_serve)
    return parser


# The extra each command needs beyond the core package.
EXTRAS = {"demo": "sim,train", "sim": "sim", "train": "train", "eval": "sim", "serve": "serve"}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sub = getattr(args, "sim_command", None) or getattr(args, "data_command", None)
    name = " ".join(filter(None, [args.command, sub]))
    try:
        return args.run(args)
    except (ValueError, OSError) as exc:  # bad input, a missing or unwritable path
        print(f"fourdvla {name}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional dependency: say which extra brings it
        extra = EXTRAS.get(args.command, "all")
        print(
            f"fourdvla {name}: error: {exc}; install the {extra!r} extra "
            f"(pip install -e '.[{extra}]')",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
