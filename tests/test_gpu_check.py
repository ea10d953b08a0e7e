"""scripts/gpu_check.sh: valid bash, its GPU stages' arguments accepted by the benchmarks it
calls, and a dry run of every stage on the CPU with tiny models."""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.sh"


def run(*args, **env) -> subprocess.CompletedProcess:
    environment = {**os.environ, "PYTHON": sys.executable, **env}
    return subprocess.run(
        [str(SCRIPT), *args], capture_output=True, text=True, cwd=ROOT, env=environment
    )


def test_the_script_is_valid_bash_with_help_and_refuses_unknown_options():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    assert "under 10 minutes" in run("--help").stdout
    refused = run("--bogus")
    assert refused.returncode == 2 and "unknown option --bogus" in refused.stderr


def test_the_benchmarks_take_the_gpu_stages_arguments():
    printed = run("--print")
    assert printed.returncode == 0, printed.stderr
    commands = [shlex.split(line) for line in printed.stdout.splitlines()]
    assert [Path(c[1]).name for c in commands] == [
        "step_latency.py",
        "step_latency.py",
        "train_throughput.py",
        "eval_throughput.py",
    ]
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import step_latency

    for command in commands:
        script = ROOT / command[1]
        usage = subprocess.run(
            [sys.executable, str(script), "--help"], capture_output=True, text=True, check=True
        ).stdout
        flags = {word for word in command[2:] if word.startswith("--")}
        assert all(flag in usage for flag in flags), (script.name, flags)
        assert command[command.index("--device") + 1] == "cuda"
        if script.name == "step_latency.py":
            configs = command[command.index("--configs") + 1].split(";")
            assert configs[0] == "single frame" and set(configs) <= set(step_latency.CONFIGS)
    assert "--preset internvl2.5-4b" in printed.stdout
    assert "--preset-1b internvl2.5-1b" in printed.stdout


@pytest.mark.slow  # every stage on a CPU, tiny models: minutes on two shared cores
def test_a_cpu_dry_run_writes_every_stages_json(tmp_path):
    done = run("--quick", "--out", str(tmp_path), DEVICE="cpu")
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((tmp_path / "gpu_check.json").read_text())
    assert summary["device"] == "cpu" and summary["quick"]
    assert [s["stage"] for s in summary["stages"] if s["ok"]] == [
        "step_latency_1b",
        "step_latency_4b",
        "train_throughput_1b",
        "eval_libero",
    ]
    latency = json.loads((tmp_path / "step_latency_1b.json").read_text())
    assert [r["config"] for r in latency["results"]] == ["single frame", "MBS, cached"]
    train = json.loads((tmp_path / "train_throughput_1b.json").read_text())
    assert [r["gradient_checkpointing"] for r in train["rows"]] == [False, True]
    assert {r["preset"] for r in train["rows"]} == {"tiny"}
    evaluation = json.loads((tmp_path / "eval_libero.json").read_text())["results"]
    assert evaluation["inference"] == "batched" and evaluation["complete"]
    assert evaluation["model_host"]["steps"] == 4  # 2 episodes of 2 policy steps
