"""The spatial experiments end to end in their quick form: record, train both arms, evaluate
closed loop, results per run, summary, table and plot; a second run skips what is done."""

import dataclasses
import hashlib
import json
import subprocess
import sys
import threading

import pytest
from safetensors.torch import load_file
from scipy.stats import beta

pytest.importorskip("libero.libero", reason="needs the sim extra")

from fourdvla.cli import main
from fourdvla.experiments import ChaosProtocol, MVBenchProtocol, run_chaos, run_mvbench
from fourdvla.experiments.common import record, seeds_to_run, store_of
from fourdvla.experiments.history import HistoryProtocol
from fourdvla.experiments.results import (
    ResultsFolder,
    interval,
    pooled,
    protocol_id,
    seed_test,
)
from fourdvla.model import FourDVLAConfig


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiments")
    out, results = root / "out", root / "chaos"
    command = [sys.executable, "-m", "fourdvla.cli", "experiment", "chaos", "--quick"]
    command += ["--out", str(out), "--results", str(results), "--workers", "0"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return root, done.stdout


def test_chaos_quick_writes_a_result_per_run_and_a_summary(quick):
    root, stdout = quick
    results = root / "chaos"
    protocol = ChaosProtocol.quick()
    names = {f"{arm}_level{lvl}_seed0" for arm in ("rgb", "3d") for lvl in (0, 1)}
    assert {p.stem for p in results.glob("*_seed0.json")} == names
    run = json.loads((results / "3d_level1_seed0.json").read_text())
    assert run["rotation_deg"] == 90.0 and run["arm"] == "3d" and run["episodes"] == 2
    assert set(run["per_view"]) == {"mv_000", "mv_060"}
    assert run["protocol_id"] == ResultsFolder(results, protocol, "chaos").id
    summary = json.loads((results / "summary.json").read_text())
    assert summary["complete"] and set(summary["cells"]) == {"rgb/0", "3d/0", "rgb/1", "3d/1"}
    assert (results / "chaos.png").stat().st_size > 0
    assert "| 1 (±90°) | 3d |" in stdout and "(complete)" in stdout
    # The runs trained the recipe's arms: the same data, the spatial embedding only in 3d.
    recipe = json.loads((root / "out" / "runs" / "rgb_level1_seed0" / "recipe.json").read_text())
    assert recipe["model"]["spatial"] is False and recipe["chaos_rotation_deg"] == 90.0
    assert recipe["view_pool"] == ["mv_000", "mv_060"]


def test_a_second_run_skips_finished_runs_and_refuses_another_protocol(quick):
    root, _ = quick
    results = root / "chaos"
    before = {p.name: p.stat().st_mtime_ns for p in results.glob("*_seed0.json")}
    run_chaos(ChaosProtocol.quick(), root / "out", results, workers=0, progress=False)
    assert before == {p.name: p.stat().st_mtime_ns for p in results.glob("*_seed0.json")}
    # --report summarises what is there and runs nothing, not even with its folders gone.
    (results / "table.md").unlink()
    argv = ["experiment", "chaos", "--quick", "--report", "--results", str(results)]
    assert main([*argv, "--out", str(root / "nowhere")]) == 0
    assert "| 0 (±0°) | rgb |" in (results / "table.md").read_text()
    assert not (root / "nowhere").exists()
    assert before == {p.name: p.stat().st_mtime_ns for p in results.glob("*_seed0.json")}
    other = ChaosProtocol(recording=ChaosProtocol.quick().recording, seeds=(0,))
    with pytest.raises(ValueError, match="another protocol"):
        run_chaos(other, root / "out", results, workers=0, progress=False)


HOLD = """
import sys
from pathlib import Path
from fourdvla.experiments.common import claimed
with claimed(Path(sys.argv[1]), sys.argv[2]) as ours:
    print("held" if ours else "refused", flush=True)
    sys.stdin.read()
"""


def test_a_run_another_driver_is_running_is_left_to_it(quick):
    root, _ = quick
    out, results = root / "out", root / "chaos"
    path = results / "3d_level1_seed0.json"
    finished = json.loads(path.read_text())
    path.unlink()
    command = [sys.executable, "-c", HOLD, str(out), "3d_level1_seed0"]
    holder = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        run_chaos(ChaosProtocol.quick(), out, results, workers=0, progress=False)
        assert not path.exists()  # the other process's to write
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    # Its lock went with it: the run is this driver's now (the same weights, tested again).
    run_chaos(ChaosProtocol.quick(), out, results, workers=0, progress=False)
    again = json.loads(path.read_text())
    assert again["weights_sha256"] == finished["weights_sha256"]
    assert again["per_view"] == finished["per_view"]


def test_a_store_another_driver_is_recording_is_waited_for(quick):
    root, _ = quick
    out, recording = root / "out", ChaosProtocol.quick().recording
    store = store_of(out, recording)
    command = [sys.executable, "-c", HOLD, str(out), store.name]
    holder = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    recorder = threading.Thread(target=record, args=(recording, store, 0, False))
    try:
        assert holder.stdout.readline().strip() == "held"
        recorder.start()
        recorder.join(timeout=3)
        assert recorder.is_alive()  # waiting for the other recorder, not recording beside it
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    recorder.join(timeout=60)
    assert not recorder.is_alive()  # the store was full: nothing left to record


def test_mvbench_quick_evaluates_training_and_test_views(quick):
    root, _ = quick
    results = root / "mvbench"
    summary = run_mvbench(
        MVBenchProtocol.quick(), root / "out", results, workers=0, progress=False, ablate=True
    )
    assert summary["complete"] and set(summary["arms"]) == {"rgb", "3d", "3d-ablated"}
    for arm in ("rgb", "3d", "3d-ablated"):
        cells = summary["arms"][arm]
        assert set(cells["in_view"]["per_view"]) == {"mv_000", "mv_060"}
        assert set(cells["cross_view"]["per_view"]) == {"mv_030"}
    assert "cross_view_gap_points" in summary
    # The ablation is the 3d model without its embedding's weights, tested on the same views.
    ablated = root / "out" / "runs" / "3d_seed0_nochaos" / "model_no_spatial"
    config = json.loads((ablated / "config.json").read_text())
    assert config["spatial"] is False
    assert not any(
        k.startswith("spatial_embedding") for k in load_file(ablated / "model.safetensors")
    )
    assert json.loads((results / "3d-ablated_seed0.json").read_text())["arm"] == "3d-ablated"
    assert (results / "mvbench_polar.png").stat().st_size > 0
    assert "| 3d |" in (results / "table.md").read_text()


def test_pooled_statistics_against_a_direct_computation():
    runs = [
        {"seed": 0, "successes": 3, "episodes": 6, "per_view": {"a": [1, 3], "b": [2, 3]}},
        {"seed": 1, "successes": 6, "episodes": 6, "per_view": {"a": [3, 3], "b": [3, 3]}},
    ]
    cell = pooled(runs)
    assert cell["per_seed"] == {"0": [3, 6], "1": [6, 6]} and cell["crashed"] is None
    assert pooled([{**r, "crashed": 0} for r in runs])["crashed"] == 0
    assert (cell["successes"], cell["episodes"]) == (9, 12) and cell["pc_success"] == 75.0
    assert cell["seed_mean"] == 75.0 and cell["seed_std"] == 25.0
    assert cell["per_view"] == {"a": pytest.approx(200 / 3), "b": pytest.approx(250 / 3)}
    assert cell["view_std"] == pytest.approx(25 / 3)
    # Clopper-Pearson: the beta quantiles; with no success the upper end is 1 - 0.025^(1/n).
    low, high = beta.ppf(0.025, 9, 4), beta.ppf(0.975, 10, 3)
    assert cell["ci95"] == pytest.approx([100 * low, 100 * high], abs=1e-6)
    assert interval(0, 10) == pytest.approx((0.0, 100 * (1 - 0.025**0.1)), abs=1e-6)


def test_seeds_to_run_keeps_the_protocol_order_and_refuses_unknown_seeds():
    protocol = ChaosProtocol()
    assert seeds_to_run(protocol, None) == (0, 1, 2)
    assert seeds_to_run(protocol, (2, 1)) == (1, 2)
    with pytest.raises(ValueError, match=r"\[7\] are not in the protocol's seeds"):
        seeds_to_run(protocol, (1, 7))


def test_history_quick_runs_each_arm_and_tests_the_history_models_without_history(tmp_path):
    out, results = tmp_path / "out", tmp_path / "history"
    command = [sys.executable, "-m", "fourdvla.cli", "experiment", "history", "--quick"]
    command += ["--out", str(out), "--results", str(results), "--workers", "0", "--ablate"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    # single has no history to remove; proprio is not a seeded arm
    names = {"single_seed0", "mbs_seed0", "mbs-nohistory_seed0", "proprio_seed0"}
    assert {p.stem for p in results.glob("*_seed0.json")} == names
    run = json.loads((results / "mbs_seed0.json").read_text())
    assert run["group"] == "sampler (k = 3, n = 10)" and run["episodes"] == 1
    assert set(run["per_task"]) == {"task0"} and run["crashed"] == 0
    # What a claim rests on is in the results folder: the episodes, the weights' hash, the loss.
    episodes = (results / "mbs_seed0.episodes.jsonl").read_text().splitlines()
    assert [json.loads(e)["task"] for e in episodes] == [0]
    weights = out / "runs" / "mbs_seed0" / "model" / "model.safetensors"
    assert run["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    metrics = (out / "runs" / "mbs_seed0" / "metrics.jsonl").read_text().splitlines()
    last = json.loads(metrics[-1])  # 4 steps: none a multiple of 10, so only the last is kept
    assert run["losses"]["step"] == [4] and run["losses"]["loss"] == [last["loss"]]
    assert run["machine"]["cpu_model"] and "cpu_dtype" in run["machine"]
    # The proprioceptive arm reads LIBERO's state in closed loop: its episode runs, no crash.
    proprio = json.loads((results / "proprio_seed0.json").read_text())
    assert proprio["crashed"] == 0 and proprio["episodes"] == 1
    ablated = json.loads((results / "mbs-nohistory_seed0.json").read_text())
    assert ablated["arm"] == "mbs-nohistory" and ablated["episodes"] == 1
    # The arms differ in k only; the ablation is the mbs model read with k = 1.
    recipe = json.loads((out / "runs" / "single_seed0" / "recipe.json").read_text())
    assert recipe["model"]["num_frames"] == 1 and recipe["model"]["views"] == ["agentview"]
    config = json.loads(
        (out / "runs" / "mbs_seed0" / "model_nohistory" / "config.json").read_text()
    )
    assert config["num_frames"] == 1 and config["window"] == 10
    weights = load_file(out / "runs" / "mbs_seed0" / "model" / "model.safetensors")
    assert (
        weights.keys()
        == load_file(out / "runs" / "mbs_seed0" / "model_nohistory" / "model.safetensors").keys()
    )
    summary = json.loads((results / "summary.json").read_text())
    assert summary["complete"]
    assert set(summary["cells"]) == {"single", "mbs", "mbs-nohistory", "proprio"}
    table = (results / "table.md").read_text()
    assert "| sampler (k = 3, n = 10) | single |" in table and "| 73.8 |" in table
    assert (results / "history.png").stat().st_size > 0


def test_the_budget_experiment_is_the_history_one_with_other_arms():
    """Only the arms differ, so the budget's mbs run is the history experiment's own (one run
    folder, trained and evaluated once), and every option builds a valid tiny model."""
    history, budget = HistoryProtocol(), HistoryProtocol.budget()
    assert dataclasses.replace(budget, arms=history.arms, seeded=history.seeded) == history
    assert protocol_id(budget) != protocol_id(history)  # results kept apart
    mbs = next(a for a in history.arms if a.name == "mbs")
    assert budget.recipe(budget.arms[0], 1) == history.recipe(mbs, 1)
    for arm in budget.arms[1:]:
        recipe = budget.recipe(arm, 0)
        config = FourDVLAConfig.from_preset(recipe.preset, **recipe.model)
        tokens = config.tokens_per_history_frame()
        assert tokens == (1 if config.history_pool == 2 else 4), arm.name


def test_the_long_chaos_variant_changes_only_the_steps_and_trains_in_folders_of_its_own():
    default, long = ChaosProtocol(), ChaosProtocol.long()
    assert dataclasses.replace(long, training=default.training, levels=default.levels) == default
    assert long.levels == (default.levels[0], default.levels[-1])
    assert long.training.steps == 3 * default.training.steps
    # The default's id is the one its committed results were made under; the variant's differs.
    assert protocol_id(default) == "34fa323aaec7"
    assert protocol_id(long) != protocol_id(default)
    assert default.run_dir("3d_level3_seed0") == "3d_level3_seed0"
    assert ChaosProtocol.quick().run_dir("3d_level1_seed0") == "3d_level1_seed0"
    assert long.run_dir("3d_level1_seed0") == "3d_level1_seed0_steps3000"


def test_recording_starts_no_worker_when_the_store_has_every_trajectory(tmp_path):
    from helpers import make_episode

    from fourdvla.data.store import EpisodeStore
    from fourdvla.experiments.common import Recording, record

    recording = Recording(init_states=(0, 1), pool=(0, 60), views_per_trajectory=1, size=32)

    def recorded(render_mode="no-msaa"):  # an episode as this recording would have made it
        episode = make_episode(steps=3, size=(32, 32), views=("agentview",))
        metadata = {**episode.metadata, "render_mode": render_mode}
        cameras = {"mv_000": episode.cameras["agentview"]}
        return dataclasses.replace(episode, cameras=cameras, metadata=metadata)

    store_dir = tmp_path / "episodes"
    store = EpisodeStore(store_dir, create=True)
    first, second = (job.name for job in recording.jobs(store_dir))
    store.write(first, recorded())
    # workers=-1 is refused by the worker pool, so a call that reaches it raises
    with pytest.raises(ValueError, match="workers: must be >= 0"):
        record(recording, store_dir, workers=-1, progress=False)
    store.write(second, recorded())
    record(recording, store_dir, workers=-1, progress=False)  # nothing missing: no pool
    # One store never mixes render modes: an episode rendered otherwise is refused.
    store.write(second, recorded("fast"))
    with pytest.raises(ValueError, match=r"recorded otherwise \(render mode fast \(now no-msaa\)"):
        record(recording, store_dir, workers=-1, progress=False)


def test_a_trajectory_the_expert_failed_is_remembered_and_not_rolled_out_again(tmp_path):
    from fourdvla.data.store import EpisodeStore
    from fourdvla.experiments.common import EXPERT_FAILED, expert_failures
    from fourdvla.experiments.pretrain import Corpus

    # The one corpus trajectory the expert fails (the expert is deterministic, the views and
    # the image size do not change what it does).
    corpus = Corpus(tasks=(("libero_spatial", 4),), init_states=(1,), size=32)
    store = tmp_path / "episodes"
    record(corpus, store, workers=0, progress=False)
    assert len(EpisodeStore(store)) == 0
    assert expert_failures(store) == {
        "libero_spatial_task04_init01": "the expert's rollout failed the task"
    }
    assert json.loads((store / EXPERT_FAILED).read_text()) == expert_failures(store)
    # workers=-1 is refused by the worker pool: the second call must not roll it out again
    record(corpus, store, workers=-1, progress=False)


def test_a_remembered_expert_failure_is_skipped_and_the_other_trajectories_recorded(tmp_path):
    from fourdvla.experiments.common import EXPERT_FAILED, Recording

    recording = Recording(init_states=(0, 1), pool=(0, 60), views_per_trajectory=1, size=32)
    store = tmp_path / "episodes"
    first, second = (job.name for job in recording.jobs(store))
    store.mkdir()
    (store / EXPERT_FAILED).write_text(json.dumps({first: "the expert's rollout failed"}))
    with pytest.raises(ValueError, match="workers: must be >= 0"):  # the second is missing
        record(recording, store, workers=-1, progress=False)
    (store / EXPERT_FAILED).write_text(json.dumps({first: "failed", second: "failed"}))
    record(recording, store, workers=-1, progress=False)  # nothing left to roll out: no pool


def test_seed_level_tests_against_a_direct_computation():
    from itertools import combinations

    from scipy.stats import ttest_ind

    def cell(counts):
        return {"per_seed": {str(i): [k, 18] for i, k in enumerate(counts)}}

    a, b = [16, 13, 13, 8], [9, 7, 10, 13]
    test = seed_test(cell(a), cell(b))
    x, y = [100 * k / 18 for k in a], [100 * k / 18 for k in b]
    welch = ttest_ind(x, y, equal_var=False)
    assert test["welch_p"] == pytest.approx(welch.pvalue) and test["seeds"] == [4, 4]
    assert test["difference_points"] == pytest.approx(sum(x) / 4 - sum(y) / 4)
    # The exact permutation p: the share of the 70 relabellings at least as far from 0.
    pooled_rates, observed = x + y, abs(sum(x) / 4 - sum(y) / 4)
    diffs = []
    for chosen in combinations(range(8), 4):
        u = [pooled_rates[i] for i in chosen]
        v = [pooled_rates[i] for i in range(8) if i not in chosen]
        diffs.append(abs(sum(u) / 4 - sum(v) / 4))
    share = sum(d >= observed - 1e-9 for d in diffs) / len(diffs)
    assert test["permutation_p"] == pytest.approx(share)
    assert test["smallest_permutation_p"] == pytest.approx(2 / 70)
    # Every seed alike within each arm, the arms apart: Welch's p is 0, the permutation's is
    # its floor; one seed a side cannot be tested.
    apart = seed_test(cell([9, 9, 9]), cell([0, 0, 0]))
    assert apart["welch_p"] == 0.0 and apart["permutation_p"] == pytest.approx(0.1)
    assert seed_test(cell([9]), cell([3, 4]))["welch_p"] is None


def test_results_of_a_run_with_crashes_are_refused_and_more_seeds_keep_the_protocol(tmp_path):
    protocol = ChaosProtocol()
    folder = ResultsFolder(tmp_path, protocol, "chaos")
    folder.save("rgb_level0_seed0", {"seed": 0, "successes": 1, "episodes": 2, "crashed": 0})
    assert folder.load("rgb_level0_seed0")["crashed"] == 0
    folder.save("3d_level0_seed0", {"seed": 0, "crashed": 2, "crash_reasons": ["ValueError: x"]})
    with pytest.raises(ValueError, match=r"2 crashed episodes .*ValueError: x"):
        folder.load("3d_level0_seed0")
    # A protocol given more seeds reads the runs made under it with fewer; any other change
    # does not.
    more = ResultsFolder(tmp_path, dataclasses.replace(protocol, seeds=(0, 1, 2, 3)), "chaos")
    assert more.id != folder.id and more.load("rgb_level0_seed0")["successes"] == 1
    other = ResultsFolder(tmp_path, dataclasses.replace(protocol, levels=(0.0,)), "chaos")
    with pytest.raises(ValueError, match="another protocol"):
        other.load("rgb_level0_seed0")


def test_a_crashing_evaluation_writes_no_results(tmp_path):
    """Every episode of a model that reads 5 state values (LIBERO sends 8) raises: the run is
    refused with the reason, not counted as 0 successes."""
    from fourdvla.experiments.common import CrashedEpisodes, Evaluation, Recording, evaluate_run
    from fourdvla.model import FourDVLA

    checkpoint = tmp_path / "model"
    model = FourDVLA.from_preset("tiny", views=("rig",), proprio=True, proprio_dim=5, chunk=8)
    model.save_pretrained(checkpoint)
    recording = Recording(init_states=(0,), pool=(0,), views_per_trajectory=1, size=32)
    evaluation = Evaluation(init_states=(40,), max_steps=2)
    with pytest.raises(CrashedEpisodes, match=r"1 of 1 episodes crashed \(1 x ValueError: state"):
        evaluate_run(checkpoint, tmp_path / "eval", (0,), recording, evaluation, 0, False)


def test_recordings_that_differ_in_what_they_record_never_share_a_store(tmp_path):
    from fourdvla.experiments.common import Recording, store_of

    recording = Recording(init_states=(0, 1), pool=(0, 60), views_per_trajectory=1)
    store = store_of(tmp_path, recording)
    assert store == store_of(tmp_path, dataclasses.replace(recording))  # the same: shared
    described = json.loads((store / "recording.json").read_text())
    assert described["init_states"] == [0, 1] and described["size"] == 128
    for change in ({"size": 64}, {"pool": (0, 120)}, {"reflections": False}, {"task": 1}):
        assert store_of(tmp_path, dataclasses.replace(recording, **change)) != store
