"""The demo's whole loop, shrunk (`fourdvla demo --quick`): record, train both arms, evaluate
both, report; and what it refuses before recording."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")


def test_quick_demo_runs_both_arms_writes_a_report_and_resumes(tmp_path):
    from fourdvla.experiments.results import interval

    out = tmp_path / "demo"
    command = [sys.executable, "-m", "fourdvla.cli", "demo", "--quick", "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "MV-Bench in-view" in done.stdout and "RGB-D, spatial tokens" in done.stdout
    assert "EGLError" not in done.stderr  # every GL context freed before EGL shuts down

    report = out / "report"
    results = json.loads((report / "results.json").read_text())
    assert set(results["arms"]) == {"rgb", "3d"}
    assert results["view_azimuths_deg"] == [0, 60]  # the quick recording's pool
    for arm, cells in results["arms"].items():
        # one held-out init state from each of the two training views, both evaluated
        assert cells["episodes"] == 2 and set(cells["per_view"]) == {"mv_000", "mv_060"}
        assert cells["ci95"] == pytest.approx(list(interval(cells["successes"], 2)))
        assert (report / f"rollout_{arm}.mp4").stat().st_size > 1000
        recipe = json.loads((out / "runs" / f"{arm}_seed0_nochaos" / "recipe.json").read_text())
        assert recipe["model"]["spatial"] is (arm == "3d")  # the one difference between arms
        assert recipe["view_pool"] == ["mv_000", "mv_060"]
    assert results["gap_points"] == pytest.approx(
        results["arms"]["3d"]["pc_success"] - results["arms"]["rgb"]["pc_success"]
    )
    assert "one training seed is one draw" in done.stdout and results["machine"]["cpu_model"]
    for cells in results["arms"].values():  # what says "the same model" and "no crash"
        assert cells["crashed"] == 0 and len(cells["weights_sha256"]) == 64
    assert (report / "loss.png").stat().st_size > 1000
    assert (report / "mvbench_polar.png").stat().st_size > 1000
    table = (report / "table.md").read_text()
    assert "cross-view" not in table and "| 3d |" in table and "| rgb |" in table
    summary = json.loads((report / "summary.json").read_text())
    assert summary["complete"] and "cross_view" not in summary["arms"]["3d"]

    # A second run reuses the recordings, the trained models and the results.
    weights = out / "runs" / "3d_seed0_nochaos" / "model" / "model.safetensors"
    trained = weights.stat().st_mtime_ns
    episodes = (out / "eval" / "mvbench_rgb_seed0" / "episodes.jsonl").read_text()
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    rerun = json.loads((report / "results.json").read_text())
    assert weights.stat().st_mtime_ns == trained
    assert (out / "eval" / "mvbench_rgb_seed0" / "episodes.jsonl").read_text() == episodes
    assert rerun["arms"] == results["arms"]


def test_a_quick_run_does_not_share_the_full_runs_folder():
    from fourdvla.demo import DemoSettings

    assert DemoSettings().out == "outputs/demo"
    assert DemoSettings.smoke().out == "outputs/demo-quick"
    assert DemoSettings.smoke(out="elsewhere").out == "elsewhere"
    assert DemoSettings.smoke().quick and not DemoSettings().quick


def test_the_demo_is_the_pretraining_experiments_scratch_arms_in_view_at_one_seed():
    from fourdvla.demo import DemoSettings
    from fourdvla.experiments import PretrainProtocol

    demo, experiment = DemoSettings().protocol(), PretrainProtocol()
    assert demo.seeds == (0,) and demo.cross_views == ()
    assert demo.arms == ("rgb", "3d")
    # the same data, training and test as that experiment's from-scratch arms at seed 0
    assert demo.recording == experiment.recording(40) and demo.recording.reflections is False
    assert demo.evaluation == experiment.evaluation
    for arm in demo.arms:
        ours = demo.training.recipe(demo.recording, arm, 0)
        assert ours == experiment.finetune_recipe(arm, 0)
    assert set(demo.recording.pool) == {a for a in experiment.views if experiment.offset(a) == 0}


def test_a_run_folder_trained_with_another_recipe_is_refused(tmp_path):
    from fourdvla.demo import DemoSettings, run_demo

    full = DemoSettings().protocol()
    recipe = full.training.recipe(full.recording, "rgb", 0)  # the full demo's recipe
    run = tmp_path / "demo" / "runs" / "rgb_seed0_nochaos"
    run.mkdir(parents=True)
    (run / "recipe.json").write_text(json.dumps(recipe.to_dict()))
    settings = DemoSettings.smoke(out=str(tmp_path / "demo"))
    with pytest.raises(ValueError, match=r"another recipe: batch_size 32 \(now 8\)"):
        run_demo(settings, progress=False)
    assert not list((tmp_path / "demo").glob("episodes*"))  # refused before recording
