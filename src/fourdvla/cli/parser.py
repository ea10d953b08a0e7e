"""What each command accepts: the argument parser, one function per command group. Each command
names its handler as ``"module:function"`` in ``fourdvla.cli``; ``main`` imports it to run."""

from __future__ import annotations

import argparse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fourdvla", description="The ``fourdvla`` command line.")
    commands = parser.add_subparsers(dest="command", required=True)
    add_smoke(commands)
    add_sim(commands)
    add_data(commands)
    add_train(commands)
    add_eval(commands)
    add_experiments(commands)
    add_probe(commands)
    add_serve(commands)
    add_calib(commands)
    return parser


def _command(commands, name: str, handler: str, **kwargs) -> argparse.ArgumentParser:
    parser = commands.add_parser(name, **kwargs)
    parser.set_defaults(handler=handler)
    return parser


def add_smoke(commands) -> None:
    smoke = _command(
        commands,
        "smoke",
        "smoke:smoke_command",
        help="run the policy end to end on synthetic RGB-D and print actions and timings",
    )
    smoke.add_argument("--preset", default="tiny", help="model preset (default: tiny)")
    smoke.add_argument("--steps", type=int, default=12)
    smoke.add_argument("--views", default="agentview,wrist", help="comma-separated camera names")
    smoke.add_argument("--window", type=int, default=20, help="temporal window n")
    smoke.add_argument("--num-frames", type=int, default=6, help="frames kept k, current included")
    smoke.add_argument("--height", type=int, default=240)
    smoke.add_argument("--width", type=int, default=320)
    smoke.add_argument("--dtype", choices=("bfloat16", "float32"), default="float32")
    smoke.add_argument("--json", help="also write the results to this JSON file")


def add_sim(commands) -> None:
    sim = commands.add_parser("sim", help="LIBERO with calibrated RGB-D (needs the sim extra)")
    sim_commands = sim.add_subparsers(dest="sim_command", required=True)
    rig = _command(
        sim_commands, "rig", "sim:rig_command", help="contact sheet of the MV-Bench camera rig"
    )
    rig.add_argument("--suite", default="libero_spatial")
    rig.add_argument("--task", type=int, default=0)
    rig.add_argument("--init-state", type=int, default=0)
    rig.add_argument("--size", type=int, default=192, help="image height = width, pixels")
    rig.add_argument("--out", default="outputs/mvbench_rig.png")

    rec = _command(
        sim_commands, "record", "sim:record_command", help="record expert or replayed episodes"
    )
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
    _render_option(rec)
    _backend_options(rec)


# fourdvla.jobs.BACKENDS, spelled out as RENDER_CHOICES are (a test checks the two agree).
BACKEND_CHOICES = ("local", "ray")


def _backend_options(command, evaluation: bool = False) -> None:
    """Where the ``--workers`` run: processes here, or Ray actors (``fourdvla.jobs.Backend``)."""
    command.add_argument(
        "--backend",
        choices=BACKEND_CHOICES,
        default="local",
        help="where the --workers run: processes on this machine, or Ray actors on a cluster "
        "(the ray extra; docs/cluster.md) (default: %(default)s)",
    )
    command.add_argument(
        "--address",
        default="",
        help="with --backend ray: the cluster, auto (the one this node belongs to), host:6379 or "
        "ray://host:10001 (default: a local Ray started for the run)",
    )
    command.add_argument(
        "--worker-cpus",
        type=float,
        default=1.0,
        help="with --backend ray: CPUs each worker asks for (default: %(default)s)",
    )
    command.add_argument(
        "--retries",
        type=int,
        default=2,
        help="with --backend ray: times a job runs again after its worker died "
        "(default: %(default)s)",
    )
    if evaluation:
        command.add_argument(
            "--model-gpus",
            type=float,
            help="with --backend ray: serve the model from one actor asking for this many GPUs "
            "(the batched server), the simulators acting through it from CPU workers "
            "(default: each worker loads the model)",
        )


# fourdvla.sim.env.RENDER_MODES' names, spelled out: importing the simulator package here would
# load torch for `fourdvla --help` (a test checks the two agree).
RENDER_CHOICES = ("libero", "no-msaa", "fast")


def _render_option(command, advice: str = "") -> None:
    command.add_argument(
        "--render",
        choices=RENDER_CHOICES,
        default="libero",
        help="render mode: libero (LIBERO's look: 4x multisampling, reflections), no-msaa "
        "(without multisampling), fast (without multisampling or reflections: about 2.5x "
        f"faster on software GL, the same depth, K and poses){'; ' + advice if advice else ''} "
        "(default: %(default)s)",
    )


def add_data(commands) -> None:
    data = commands.add_parser("data", help="episode stores and conversions")
    data_commands = data.add_subparsers(dest="data_command", required=True)
    info = _command(data_commands, "info", "data:info_command", help="summarise an episode store")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")

    render = _command(
        data_commands,
        "libero-render",
        "data:libero_render_command",
        help="re-render LIBERO demo HDF5 files with RGB-D and calibration",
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
    _backend_options(render)
    _add_droid(data_commands)
    _add_rgb_only(data_commands)
    ver = _command(
        data_commands, "verify", "data:verify_command", help="check a sharded dataset's checksums"
    )
    ver.add_argument("path")


def _add_droid(data_commands) -> None:
    droid = _command(
        data_commands,
        "droid",
        "data:droid_command",
        help="convert DROID's raw release: stereo depth, calibration, preprocessing",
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
    _add_preprocessing(droid)
    _backend_options(droid)


def _add_rgb_only(data_commands) -> None:
    rgb = _command(
        data_commands,
        "rgb-only",
        "data:rgb_only_command",
        help="convert LeRobotDataset v3 or RLDS DROID releases (no depth)",
    )
    rgb.add_argument("format", choices=("lerobot", "rlds"))
    rgb.add_argument("path", help="LeRobot dataset root, or a folder / file of RLDS tfrecords")
    rgb.add_argument("--out", required=True, help="episode store to write into")
    rgb.add_argument(
        "--include-failures",
        action="store_true",
        help="RLDS: convert failed demonstrations too (the paper pretrains on successes only)",
    )
    _add_preprocessing(rgb)


def _add_preprocessing(parser: argparse.ArgumentParser) -> None:
    """The paper's DROID preprocessing, shared by the conversions."""
    parser.add_argument("--size", default="448x252", help="WxH frames are resized to, or native")
    parser.add_argument("--keep-stationary", action="store_true", help="keep stationary frames")
    parser.add_argument("--max-actions", type=int, default=600, help="drop longer (0: keep all)")
    parser.add_argument(
        "--downsample-to", type=int, default=100, help="actions per trajectory (0: all)"
    )


def add_train(commands) -> None:
    # tyro reads train's options in the handler (it knows the recipe's fields, which this parser
    # must not import): argparse hands over every word. prefix_chars="+" makes none of them an
    # argparse option, -h and --help included, so they all land in argv as given.
    tr = _command(
        commands,
        "train",
        "train:train_command",
        help="train a 4D-VLA recipe on an episode store (fourdvla train --help: every field)",
        add_help=False,
        prefix_chars="+",
    )
    tr.add_argument("argv", nargs=argparse.REMAINDER, help="--recipe NAME and the recipe's fields")


def add_eval(commands) -> None:
    ev = _command(
        commands, "eval", "eval:eval_command", help="closed-loop evaluation (needs the sim extra)"
    )
    ev.add_argument("benchmark", choices=["libero", "mvbench"])
    ev.add_argument(
        "checkpoint",
        nargs="?",
        help="a from_pretrained folder or a Hub repository id (or --server)",
    )
    ev.add_argument(
        "--server",
        help="ws://host:port of a fourdvla serve running the model, instead of a checkpoint: "
        "the simulator runs here",
    )
    ev.add_argument(
        "--revision",
        help="the Hub repository's branch, tag or commit when the checkpoint is a repository id "
        "(default main)",
    )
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
    _render_option(ev, "evaluate as the training data was rendered")
    ev.add_argument(
        "--allow-crashes",
        action="store_true",
        help="exit 0 even when episodes crashed (raised instead of acting); by default a crash "
        "is a defect and the command exits 1",
    )
    _backend_options(ev, evaluation=True)


def add_probe(commands) -> None:
    probe = _command(
        commands,
        "probe",
        "experiments:probe_command",
        help="measure what a trained run's model reads (fourdvla.experiments.probes): "
        "frame_tracking, absolute_clock, head_fit, embedding_scale, adaptive_keep, "
        "history_frames; `fourdvla probe NAME --help` for its options",
        add_help=False,
    )
    probe.add_argument("name", help="the probe")
    probe.add_argument("args", nargs=argparse.REMAINDER, help="the probe's own options")


def add_experiments(commands) -> None:
    demo = _command(
        commands,
        "demo",
        "experiments:demo_command",
        help="record, train and evaluate a tiny 4D-VLA with and without its spatial tokens "
        "on CPU (MV-Bench in-view, one seed)",
    )
    demo.add_argument("--quick", action="store_true", help="a smoke run of a few minutes")
    demo.add_argument(
        "--out", help="default outputs/demo, or outputs/demo-quick with --quick (kept apart)"
    )
    demo.add_argument("--workers", type=int, default=2)

    exp = _command(
        commands,
        "experiment",
        "experiments:experiment_command",
        help="the paper's experiments, resumable run by run: coordinate chaos, MV-Bench, history "
        "and its ablation arms, the history token budget, cross-scene pretraining",
    )
    # Named, not listed here: the registry imports the experiments, and with them torch, which
    # `fourdvla --help` must not wait for (`fourdvla experiment list` names them).
    exp.add_argument(
        "name",
        help="an experiment (`fourdvla experiment list` names them: chaos, chaos-long, "
        "history, history-budget, mvbench, pretrain, pretrain-pilot), `list`, or `queue` (every "
        "experiment the driver runs, seed by seed)",
    )
    exp.add_argument("--out", default="", help="recordings, runs and evaluations")
    exp.add_argument("--results", default="", help="one JSON per finished run, then the summary")
    exp.add_argument("--workers", type=int, default=2, help="simulator processes")
    exp.add_argument("--quick", action="store_true", help="a smoke run of a few minutes")
    exp.add_argument(
        "--ablate",
        action="store_true",
        help="also test each model without its input under study (3d: the spatial embedding; "
        "history: the history frames): is that input used at all?",
    )
    exp.add_argument(
        "--seeds",
        default="",
        help="comma-separated: run only these of the protocol's seeds now (default: all)",
    )
    exp.add_argument(
        "--report", action="store_true", help="summarise the finished runs only; run nothing"
    )
    _backend_options(exp, evaluation=True)


def add_calib(commands) -> None:
    calib = commands.add_parser("calib", help="check a camera calibration file")
    calib_commands = calib.add_subparsers(dest="calib_command", required=True)
    check = _command(
        calib_commands,
        "check",
        "calib:check_command",
        help="project the end effector into every camera of an episode: overlays, a video, the "
        "base-frame point cloud, and on simulator episodes the error against the truth",
    )
    check.add_argument("episode_or_store", help="an episode .h5 file or an episode store")
    check.add_argument("--cameras", required=True, help="the calibration file (YAML or JSON)")
    check.add_argument("--episode", help="which episode of a store (default: the first)")
    check.add_argument("--out", help="default outputs/calib_check/<episode>")
    libero = _command(
        calib_commands,
        "libero",
        "calib:libero_command",
        help="write a LIBERO scene's calibration file for serve --adapter openpi-libero",
    )
    libero.add_argument("--suite", default="libero_spatial")
    libero.add_argument("--task", type=int, default=0)
    libero.add_argument("--size", type=int, default=256, help="the harness's render size")
    libero.add_argument("--out", default="libero_cams.yaml")


def add_serve(commands) -> None:
    sv = _command(
        commands,
        "serve",
        "serve:serve_command",
        help="serve a checkpoint to robots (websocket + HTTP)",
        allow_abbrev=False,  # else --api-key would pass as --api-key-file's abbreviation
    )
    sv.add_argument("checkpoint", help="a from_pretrained folder or a Hub repository id")
    sv.add_argument(
        "--revision",
        help="the Hub repository's branch, tag or commit when the checkpoint is a repository id "
        "(default main)",
    )
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument(
        "--api-key-file",
        help="file holding the API key, required to bind a non-loopback address (or set "
        "FOURDVLA_API_KEY; never on the command line, where ps shows it)",
    )
    sv.add_argument("--max-batch", type=int, default=8)
    sv.add_argument("--max-wait-ms", type=float, default=5.0)
    sv.add_argument("--max-message-mb", type=int, default=32)
    sv.add_argument("--max-image-side", type=int, default=2048)
    sv.add_argument("--max-instruction-tokens", type=int, default=256)
    sv.add_argument("--max-queue", type=int, default=64, help="steps waiting; then 503 / 1013")
    sv.add_argument("--max-connections", type=int, default=128)
    sv.add_argument("--max-http-sessions", type=int, default=64)
    sv.add_argument("--request-timeout", type=float, default=30.0, help="seconds per step")
    sv.add_argument("--ws-idle-timeout", type=float, default=300.0, help="seconds")
    sv.add_argument("--shutdown-grace", type=float, default=10.0, help="seconds, on SIGTERM")
    sv.add_argument(
        "--transport-nice",
        type=int,
        default=10,
        help="nice levels the network threads run below the model's (0-19; 0: the same)",
    )
    sv.add_argument(
        "--allowed-origins",
        default="",
        help="comma-separated browser origins allowed (default: none; requests without an "
        "Origin header, as robots send, are not affected)",
    )
    sv.add_argument("--tls-certfile", help="serve https / wss with this certificate (PEM)")
    sv.add_argument("--tls-keyfile", help="the certificate's private key (PEM)")
    sv.add_argument("--device", default=None, help="e.g. cuda (default: where it loads)")
    sv.add_argument("--dtype", choices=["float32", "bfloat16"], default=None)
    sv.add_argument(
        "--cameras",
        help="calibration file (YAML or JSON: K, cam_to_base or cam_to_ee per camera), so "
        "requests may leave K and cam_to_base out (docs/serving.md)",
    )
    sv.add_argument(
        "--adapter",
        choices=("native", "openpi-libero", "openvla"),
        default="native",
        help="the peer protocol: openpi's LIBERO harness on the websocket, or OpenVLA's "
        "deploy.py on POST /act (both need --cameras)",
    )
    sv.add_argument("--record", help="episode store to record every session's episodes into")
    sv.add_argument(
        "--record-max-mb", type=int, default=10240, help="stop recording past this size (MB)"
    )
