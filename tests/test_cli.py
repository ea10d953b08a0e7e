import argparse
import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

from fourdvla.cli import build_parser, experiments, main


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


def handlers(parser: argparse.ArgumentParser):
    """Every (command, handler) pair under ``parser``, subcommands included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                if sub.get_default("handler"):
                    yield name, sub.get_default("handler")
                yield from handlers(sub)


def test_every_command_names_a_handler_that_exists():
    found = dict(handlers(build_parser()))
    assert len(found) == 15
    for command, handler in found.items():
        module, _, function = handler.partition(":")
        run = getattr(importlib.import_module(f"fourdvla.cli.{module}"), function, None)
        assert callable(run), f"{command}: no handler {handler}"


def test_help_does_not_wait_for_torch():
    # The handlers' modules (and with them the library and torch) load only when a command runs.
    check = "import sys; from fourdvla.cli import build_parser; build_parser().format_help(); "
    check += "assert 'torch' not in sys.modules, 'torch imported'"
    result = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_experiment_runs_the_named_protocol_into_its_folders(tmp_path, monkeypatch, capsys):
    calls = []

    def run(protocol, out, results, workers, ablate, seeds):
        calls.append((protocol, out, workers, ablate, seeds))
        Path(results).mkdir(parents=True)
        (Path(results) / "table.md").write_text("| arm | success |\n")
        return {"complete": False}

    monkeypatch.setattr(experiments, "run_mvbench", run)
    results = tmp_path / "results"
    argv = ["experiment", "mvbench", "--quick", "--results", str(results), "--ablate"]
    assert main([*argv, "--seeds", "0"]) == 0
    assert calls == [
        (experiments.MVBenchProtocol.quick(), "outputs/experiments/spatial-quick", 2, True, (0,))
    ]
    assert capsys.readouterr().out == f"| arm | success |\nresults: {results} (incomplete)\n"
    # The long chaos variant shares the spatial recordings and keeps its results apart.
    monkeypatch.setattr(experiments, "run_chaos", run)
    monkeypatch.chdir(tmp_path)
    assert main(["experiment", "chaos-long"]) == 0
    protocol, out = calls[-1][:2]
    assert (protocol, out) == (experiments.ChaosProtocol.long(), "outputs/experiments/spatial")
    assert (tmp_path / "results" / "chaos-long" / "table.md").exists()
