import json
import shutil
import subprocess
import sys

from fourdvla.cli import main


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
