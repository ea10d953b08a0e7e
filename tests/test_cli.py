import dataclasses
import importlib
import json
import re
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from fourdvla.cli import COMMANDS, main, parse_options
from fourdvla.cli.parser import find_command
from fourdvla.jobs import BACKENDS, Backend


def test_smoke_run_prints_actions_and_timings(tmp_path, capsys):
    out = tmp_path / "smoke.json"
    code = main(
        [
            "smoke",
            "--steps",
            "3",
            "--window",
            "4",
            "--num-frames",
            "3",
            "--height",
            "64",
            "--width",
            "80",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "median step" in printed and "history offsets" in printed
    result = json.loads(out.read_text())
    assert len(result["actions"]) == 3 and all(len(a) == 7 for a in result["actions"])
    assert result["median_step_ms"] > 0


def test_bad_arguments_are_clear_errors(capsys):
    assert main(["smoke", "--preset", "internvl9", "--steps", "1"]) == 2
    assert "preset: unknown 'internvl9'" in capsys.readouterr().err
    assert main(["smoke", "--views", "agentview,side", "--steps", "1"]) == 2
    assert "unknown synthetic camera 'side'" in capsys.readouterr().err
    assert main(["smoke", "--steps", "0"]) == 2
    assert "steps: must be >= 1" in capsys.readouterr().err
    assert main(["smoke", "--steps", "1", "--json", "/nonexistent/folder/x.json"]) == 2
    assert "json: the folder of /nonexistent/folder/x.json does not exist" in (
        capsys.readouterr().err
    )


def test_commands_refuse_what_they_would_ignore_or_lose(tmp_path, capsys):
    missing = str(tmp_path / "missing.hdf5")
    assert main(["data", "libero-render", missing, "--out", str(tmp_path / "store")]) == 2
    assert f"files: {missing} does not exist" in capsys.readouterr().err
    assert not (tmp_path / "store").exists()
    ckpt = str(tmp_path)
    assert main(["eval", "libero", ckpt, "--out", str(tmp_path / "e"), "--views", "train"]) == 2
    assert "views: MV-Bench azimuths" in capsys.readouterr().err
    assert main(["eval", "mvbench", ckpt, "--out", str(tmp_path / "e"), "--suite", "x"]) == 2
    assert "suite: MV-Bench is libero_spatial" in capsys.readouterr().err


def test_console_entry_point_is_installed():
    exe = shutil.which("fourdvla") or shutil.which("fourdvla", path=str(sys.prefix) + "/bin")
    assert exe, "the fourdvla command is not installed"
    result = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "smoke" in result.stdout


def test_every_command_names_a_handler_and_options_that_exist():
    assert len(COMMANDS) == 17
    for command in COMMANDS:
        module, _, function = command.handler.partition(":")
        imported = importlib.import_module(f"fourdvla.cli.{module}")
        assert callable(getattr(imported, function, None)), f"{command.words}: no handler"
        if command.options:
            assert dataclasses.is_dataclass(getattr(imported, command.options, None))


def test_help_does_not_wait_for_torch():
    # The handlers' modules (and with them the library and torch) load only when a command runs.
    check = "import sys; from fourdvla.cli import main; main(['--help']); "
    check += "assert 'torch' not in sys.modules, 'torch imported'"
    result = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "eval libero" in result.stdout and "experiment" in result.stdout


def test_every_flag_has_help_text_and_shows_its_default(capsys, monkeypatch):
    """What tyro prints for each command's options: every flag described, every default shown."""
    monkeypatch.setenv("COLUMNS", "400")  # one line per flag
    for command in COMMANDS:
        if not command.options:
            continue
        with pytest.raises(SystemExit):
            main([*command.words, "--help"])
        shown = capsys.readouterr().out
        module = importlib.import_module(f"fourdvla.cli.{command.handler.partition(':')[0]}")
        options = getattr(module, command.options)
        for field in _flags(options):
            line = _entry(shown, field)
            assert line is not None, f"{command.words}: --{field} missing from --help"
            described = re.sub(
                r"--[\w-]+|\{[^}]*\}|[A-Z]{3,}|\((default|required)[^)]*\)|[│╭╮╰╯─]", "", line
            )
            assert len(described.split()) >= 2, f"{command.words}: --{field} has no help"
            assert "(default" in line or "(required)" in line, f"--{field} shows no default"


def _entry(shown: str, field: str) -> str | None:
    """A flag's entry in tyro's help: its line and the description lines under it."""
    lines = shown.splitlines()
    start = next((i for i, li in enumerate(lines) if re.match(rf"^[│\s]*--{field}[\s,]", li)), None)
    if start is None:
        return None
    entry = [lines[start]]
    for li in lines[start + 1 :]:
        if re.match(r"^[│\s]*(--|-h)", li) or not li.strip("│ ") or li.startswith("╰"):
            break
        entry.append(li)
    return " ".join(entry)


def _flags(options) -> list[str]:
    """The dashed flag names of a dataclass's fields (a nested dataclass's fields flattened)."""
    names = []
    for field in dataclasses.fields(options):
        if dataclasses.is_dataclass(field.type if not isinstance(field.type, str) else None):
            continue
        kind = typing.get_type_hints(options, include_extras=True)[field.name]
        if "Positional" in repr(kind):
            continue
        if dataclasses.is_dataclass(typing.get_args(kind)[0] if typing.get_args(kind) else kind):
            names += _flags(typing.get_args(kind)[0])
            continue
        names.append(field.name.replace("_", "-"))
    return names


def test_the_version_and_unknown_commands(capsys):
    assert main(["--version"]) == 0 and capsys.readouterr().out.startswith("fourdvla ")
    assert main(["evaluate"]) == 2
    assert "unknown command 'evaluate'" in capsys.readouterr().err
    assert main(["eval"]) == 2
    assert "eval: choose one of libero, mvbench" in capsys.readouterr().err


def test_the_registry_drives_the_experiment_command(tmp_path, monkeypatch, capsys):
    """An experiment registered by a module is a command, with its folders, at once."""
    from dataclasses import dataclass

    from fourdvla.experiments import registry

    @dataclass(frozen=True)
    class Protocol:
        seeds: tuple[int, ...] = (0, 1)
        quick_run: bool = False

    calls, backends = [], []

    def run(protocol, out, results, workers, ablate, seeds, backend, progress=True):
        calls.append((protocol, out, results, workers, ablate, seeds))
        backends.append(backend)
        Path(results).mkdir(parents=True, exist_ok=True)
        (Path(results) / "table.md").write_text("| arm | success |\n")
        return {"complete": seeds is None}

    def report(protocol, results):
        return {"complete": True}

    experiment = registry.Experiment(
        "probe-test", "a test", Protocol, lambda: Protocol(quick_run=True), run, report, "probes"
    )
    monkeypatch.setitem(registry._REGISTERED, "probe-test", experiment)
    monkeypatch.chdir(tmp_path)
    assert main(["experiment", "probe-test", "--quick", "--seeds", "0", "--ablate"]) == 0
    assert calls[-1] == (
        Protocol(quick_run=True), "outputs/experiments/probes-quick", "results/probe-test-quick",
        2, True, (0,),
    )  # fmt: skip
    assert capsys.readouterr().out == (
        "| arm | success |\nresults: results/probe-test-quick (incomplete)\n"
    )
    assert main(["experiment", "probe-test", "--workers", "1"]) == 0
    assert calls[-1][1:] == ("outputs/experiments/probes", "results/probe-test", 1, False, None)
    assert backends == [Backend(), Backend()]  # the local pool unless --backend says otherwise
    capsys.readouterr()
    assert main(["experiment", "list"]) == 0
    listed = capsys.readouterr().out
    assert "probe-test" in listed and "mvbench" in listed and "pretrain" in listed
    assert main(["experiment", "no-such"]) == 2
    assert "unknown 'no-such'; choose from chaos" in capsys.readouterr().err


def test_every_command_that_runs_workers_takes_the_backend_options(tmp_path, capsys):
    from fourdvla.cli.args import BackendName, backend

    assert typing.get_args(BackendName) == BACKENDS

    def parse(argv):
        return parse_options(*find_command(argv))

    for argv in (
        ["sim", "record"],
        ["data", "libero-render", "demos", "--out", "store"],
        ["data", "droid", "raw", "--out", "shards"],
        ["eval", "libero", "ckpt", "--out", "eval"],
        ["experiment", "chaos"],
    ):
        assert backend(parse(argv)) == Backend()  # the local pool by default
    ray = ["--backend", "ray", "--address", "auto", "--worker-cpus", "2", "--retries", "1"]
    args = parse(["eval", "mvbench", "ckpt", "--out", "eval", *ray, "--model-gpus", "1"])
    assert backend(args) == Backend("ray", "auto", cpus=2.0, retries=1, model_gpus=1.0)
    assert backend(parse(["sim", "record", *ray])).model_gpus is None
    # A cluster address the local pool would ignore is refused before anything runs.
    out = tmp_path / "shards"
    assert main(["data", "droid", str(tmp_path), "--out", str(out), "--address", "auto"]) == 2
    assert "address and model_gpus: only with the ray backend" in capsys.readouterr().err
    assert not out.exists()
