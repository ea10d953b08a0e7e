"""The demo's whole loop, shrunk (`fourdvla demo --quick`): record, train, evaluate, report."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")


def test_quick_demo_writes_a_report_and_resumes(tmp_path):
    out = tmp_path / "demo"
    command = [sys.executable, "-m", "fourdvla.cli", "demo", "--quick", "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "held-out success" in done.stdout
    assert "EGLError" not in done.stderr  # every GL context freed before EGL shuts down

    report = out / "report"
    results = json.loads((report / "results.json").read_text())
    assert results["demonstrations"] == 3 and results["episodes"] == 1
    assert results["recipe"]["max_steps"] == 20
    assert set(results["timings_s"]) == {"record_s", "train_s", "eval_s"}
    assert (report / "loss.png").stat().st_size > 1000
    assert (report / "rollout.mp4").stat().st_size > 1000
    assert "| **all 1** |" in (report / "success.md").read_text()
    info = json.loads((out / "eval" / "eval_info.json").read_text())
    assert info["protocol"]["chunk_execution"].startswith("first 4 action(s)")
    store = json.loads(
        subprocess.run(
            [sys.executable, "-m", "fourdvla.cli", "data", "info", str(out / "episodes"), "--json"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    assert set(store["cameras"]) == {"agentview", "robot0_eye_in_hand"}

    # A second run reuses the recordings, the trained model and the finished episodes.
    weights = out / "run" / "model" / "model.safetensors"
    trained, metrics = weights.stat().st_mtime_ns, (out / "run" / "metrics.jsonl").read_text()
    episodes = (out / "eval" / "episodes.jsonl").read_text()
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    rerun = json.loads((report / "results.json").read_text())
    assert weights.stat().st_mtime_ns == trained
    assert (out / "run" / "metrics.jsonl").read_text() == metrics
    assert (out / "eval" / "episodes.jsonl").read_text() == episodes
    assert rerun["pc_success"] == results["pc_success"]


def test_demo_refuses_an_execute_longer_than_the_chunk(tmp_path):
    from fourdvla.demo import DemoSettings, run_demo

    settings = DemoSettings.quick(out=str(tmp_path / "demo"), execute=9)
    with pytest.raises(ValueError, match=r"execute: 9 must be in 1\.\.8"):
        run_demo(settings, progress=False)
    assert not (tmp_path / "demo").exists()  # refused before anything was written


def test_a_quick_run_does_not_share_the_full_runs_folder():
    from fourdvla.demo import DemoSettings

    assert DemoSettings().out == "outputs/demo"
    assert DemoSettings.quick().out == "outputs/demo-quick"
    assert DemoSettings.quick(out="elsewhere").out == "elsewhere"


def test_a_run_folder_trained_with_another_recipe_is_refused(tmp_path):
    from fourdvla.demo import DemoSettings, run_demo
    from fourdvla.train import get_recipe

    run = tmp_path / "demo" / "run"
    run.mkdir(parents=True)
    full = get_recipe("demo-cpu").override(["model.spatial=true"])  # the full demo's recipe
    (run / "recipe.json").write_text(json.dumps(full.to_dict()))
    settings = DemoSettings.quick(out=str(tmp_path / "demo"))
    with pytest.raises(
        ValueError, match=r"another recipe: batch_size 32 \(now 8\), max_steps 1500 \(now 20\)"
    ):
        run_demo(settings, progress=False)
    assert not (tmp_path / "demo" / "episodes").exists()  # refused before recording


def test_recordings_of_another_size_are_refused(tmp_path):
    from test_data import make_episode

    from fourdvla.data.store import EpisodeStore
    from fourdvla.demo import DemoSettings, run_demo

    store = EpisodeStore(tmp_path / "demo" / "episodes", create=True)
    store.write("old", make_episode(steps=3, size=(48, 64), views=("agentview",)))
    settings = DemoSettings.quick(out=str(tmp_path / "demo"))
    with pytest.raises(ValueError, match=r"recordings at \[\(48, 64\)\].*not 128 x 128"):
        run_demo(settings, progress=False)
