"""The commands: each one's words, one line of help, its handler and its options.

Options are frozen dataclasses in the handler's module, one field per flag, each with its help
text as the field's docstring; tyro builds the parser from them (the configuration library the
recipes use), so a flag's type, default and help are written once, where the handler reads
them, and ``--help`` shows every default. ``fourdvla --help`` is the list below: it imports no
handler module, since they import the library and torch (seconds).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    """``words`` (``("eval", "libero")``) run ``handler`` (``"module:function"`` in
    ``fourdvla.cli``) with the ``options`` dataclass of that module parsed from the rest of the
    command line; with ``options`` None the handler reads the words itself (``train``, whose
    defaults are the chosen recipe's; ``probe``, whose probes have their own)."""

    words: tuple[str, ...]
    handler: str
    summary: str
    options: str | None = None
    extra: str = ""  # the optional dependency group it needs, named when its import fails


COMMANDS = (
    Command(("demo",), "experiments:demo_command", "record, train and evaluate a tiny 4D-VLA "
            "with and without its spatial tokens on this CPU", "DemoOptions", "sim,train"),
    Command(("smoke",), "smoke:smoke_command", "the policy end to end on synthetic RGB-D: "
            "actions and step latency", "SmokeOptions"),
    Command(("sim", "rig"), "sim:rig_command", "contact sheet of the MV-Bench camera rig",
            "RigOptions", "sim"),
    Command(("sim", "record"), "sim:record_command", "record expert or replayed LIBERO "
            "episodes with RGB-D and calibration", "RecordOptions", "sim"),
    Command(("data", "info"), "data:info_command", "summarise an episode store", "InfoOptions"),
    Command(("data", "libero-render"), "data:libero_render_command", "re-render LIBERO demo "
            "files with RGB-D and calibration", "RenderOptions", "sim"),
    Command(("data", "droid"), "data:droid_command", "convert DROID's raw release: stereo "
            "depth, calibration, the paper's preprocessing", "DroidOptions", "droid"),
    Command(("data", "rgb-only"), "data:rgb_only_command", "convert a LeRobotDataset v3 (any "
            "layout) or an RLDS release into an episode store", "RgbOnlyOptions", "droid"),
    Command(("data", "verify"), "data:verify_command", "check a sharded dataset's checksums",
            "VerifyOptions"),
    Command(("train",), "train:train_command", "train a recipe on an episode store "
            "(fourdvla train --help: every field)", extra="train"),
    Command(("eval", "libero"), "eval:libero_command", "closed-loop evaluation in LIBERO",
            "EvalOptions", "sim"),
    Command(("eval", "mvbench"), "eval:mvbench_command", "closed-loop evaluation on MV-Bench "
            "(libero_spatial from the rig's views)", "EvalOptions", "sim"),
    Command(("experiment",), "experiments:experiment_command", "the paper's experiments, "
            "resumable run by run (`fourdvla experiment list` names them)", "ExperimentOptions",
            "sim,train"),
    Command(("probe",), "experiments:probe_command", "what a trained run's model reads "
            "(fourdvla probe NAME --help)", extra="sim,train"),
    Command(("serve",), "serve:serve_command", "serve a checkpoint to robots (websocket + "
            "HTTP)", "ServeOptions", "serve"),
    Command(("calib", "check"), "calib:check_command", "project the end effector into every "
            "camera of an episode: overlays, video, point cloud, errors", "CheckOptions", "sim"),
    Command(("calib", "libero"), "calib:libero_command", "write a LIBERO scene's calibration "
            "file for serve --adapter openpi-libero", "LiberoCamerasOptions", "sim"),
)  # fmt: skip


def find_command(argv: list[str]) -> tuple[Command, list[str]]:
    """The command the first words of ``argv`` name, and the rest; ValueError otherwise."""
    for command in sorted(COMMANDS, key=lambda c: -len(c.words)):
        if tuple(argv[: len(command.words)]) == command.words:
            return command, list(argv[len(command.words) :])
    heads = {c.words[0] for c in COMMANDS}
    if argv and argv[0] in heads:
        subs = [c.words[1] for c in COMMANDS if c.words[0] == argv[0] and len(c.words) > 1]
        raise ValueError(f"{argv[0]}: choose one of {', '.join(subs)}")
    named = argv[0] if argv else ""
    raise ValueError(f"unknown command {named!r}; `fourdvla --help` lists them")


def help_text() -> str:
    """``fourdvla --help``: the commands with one line each."""
    width = max(len(" ".join(c.words)) for c in COMMANDS)
    lines = [
        "usage: fourdvla COMMAND [OPTIONS]   (fourdvla COMMAND --help: its options and defaults)",
        "",
        "The fourdvla command line: 4D-VLA on LIBERO, DROID and your robot.",
        "",
        "commands:",
    ]
    lines += [f"  {' '.join(c.words):<{width}}  {c.summary}" for c in COMMANDS]
    lines += ["", "  --version  print the version and exit"]
    return "\n".join(lines) + "\n"
