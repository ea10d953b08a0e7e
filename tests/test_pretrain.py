"""The pretraining experiment in its quick form, end to end: the cross-scene corpus from views
drawn around each scene, two pretrained models, four fine-tuned arms evaluated in-view and off
the training views, the results, the goals and the plots; and its parts against independent
computations."""

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")

from fourdvla.data.store import EpisodeStore
from fourdvla.experiments.common import record, store_of
from fourdvla.experiments.pretrain import PretrainProtocol, run_pretrain
from fourdvla.experiments.pretrain_report import goals, table
from fourdvla.experiments.results import protocol_id
from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG, TRAIN_AZIMUTHS, RandomViews


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    summary = run_pretrain(
        PretrainProtocol.quick(), root / "out", root / "results", workers=0, progress=False
    )
    return root, summary


@pytest.mark.slow  # about five minutes: two pretrainings, four fine-tunings, 16 episodes
def test_quick_pretrains_two_models_and_fine_tunes_four_arms(quick):
    root, summary = quick
    results, runs = root / "results", root / "out" / "runs"
    names = {p.stem for p in results.glob("*_seed0.json")}
    assert names == {
        "pretrain-rgb_seed0",
        "pretrain-3d_seed0",
        *(f"{i}-{a}_demos2_seed0" for i in ("scratch", "pretrained") for a in ("rgb", "3d")),
    }
    assert summary["complete"]
    # Pretraining read the corpus's drawn views under full-circle chaos; the RGB and the 3D
    # model differ in the spatial embedding only.
    rgb, spatial = (
        json.loads((runs / f"pretrain-{a}_seed0" / "recipe.json").read_text())
        for a in ("rgb", "3d")
    )
    assert rgb["view_pool"] == ["pv_0", "pv_1"] and rgb["chaos_rotation_deg"] == 180.0
    assert {k: v for k, v in rgb.items() if k != "model"} == {
        k: v for k, v in spatial.items() if k != "model"
    }
    assert rgb["model"] == {**spatial["model"], "spatial": False}
    # The pretrained arms start from their own arm's pretrained model, the others from scratch.
    tuned = json.loads((runs / "pretrained-3d_demos2_seed0" / "recipe.json").read_text())
    assert (
        tuned["init_from"].endswith("pretrain-3d_seed0/model") and tuned["chaos_rotation_deg"] == 0
    )
    assert (
        json.loads((runs / "scratch-3d_demos2_seed0" / "recipe.json").read_text())["init_from"]
        == ""
    )
    # Fine-tuned arms: every view of the protocol, per-episode records, no crash; the
    # pretraining runs carry their loss curves.
    run = json.loads((results / "pretrained-3d_demos2_seed0.json").read_text())
    assert set(run["per_view"]) == {"mv_000", "mv_060", "mv_005", "mv_030"} and run["crashed"] == 0
    assert (
        len((results / "pretrained-3d_demos2_seed0.episodes.jsonl").read_text().splitlines()) == 4
    )
    assert json.loads((results / "pretrain-3d_seed0.json").read_text())["losses"]["step"] == [4]
    cells = summary["demos"]["2"]["arms"]
    assert set(cells) == {"scratch-rgb", "scratch-3d", "pretrained-rgb", "pretrained-3d"}
    assert set(cells["scratch-rgb"]) == {"offset0", "offset5", "offset30", "in_view", "cross_view"}
    for plot in ("dose_response.png", "pretraining_loss.png"):
        assert (results / plot).stat().st_size > 1000
    written = (results / "table.md").read_text()
    assert "### Fine-tuned on 2 target demonstrations" in written and "so far" not in written
    # Each fine-tuned arm's loss windows, and the line saying them.
    windows = summary["demos"]["2"]["finetuning_loss"]
    assert set(windows) == set(cells) and all(set(w) == {"0"} for w in windows.values())
    assert "Fine-tuning loss, mean of the first 100 steps" in written
    # The run time each stage's results files record, to set beside the plan.
    assert {k: v["runs"] for k, v in summary["run_hours"].items()} == {
        "pretraining": 2,
        "fine-tuning": 4,
        "test": 4,
    }
    assert "Run time (the results files' `train_s`" in written
    # While seeds are missing, a goal's verdict says it is on the seeds now in.
    partial = table(PretrainProtocol.quick(), summary | {"complete": False})
    assert "**met so far**" in partial or "**not met so far**" in partial


@pytest.mark.slow  # about a minute: two more pretrainings of four steps, one arm again
def test_a_fresh_machine_pretrains_again_to_the_recorded_weights(quick):
    """Results are committed and checkpoints are not: a fine-tuned arm whose pretrained model
    is missing pretrains it again, and goes on only with the weights the results record."""
    import shutil

    from fourdvla.experiments.pretrain import pretrain_run
    from fourdvla.experiments.results import ResultsFolder

    root, _ = quick
    protocol, results, out = PretrainProtocol.quick(), root / "results", root / "out"
    recorded = json.loads((results / "pretrain-3d_seed0.json").read_text())
    shutil.rmtree(out / "runs" / "pretrain-3d_seed0")
    (results / "pretrained-3d_demos2_seed0.json").unlink()
    run_pretrain(protocol, out, results, workers=0, progress=False)
    assert (out / "runs" / "pretrain-3d_seed0" / "model" / "model.safetensors").exists()
    assert json.loads((results / "pretrain-3d_seed0.json").read_text()) == recorded
    assert (results / "pretrained-3d_demos2_seed0.json").exists()
    # Without a fine-tuning to start, a finished pretraining is not run again.
    shutil.rmtree(out / "runs" / "pretrain-rgb_seed0")
    folder = ResultsFolder(results, protocol, "pretrain")
    pretrain_run(protocol, folder, out, "rgb", 0, 0, False)
    assert not (out / "runs" / "pretrain-rgb_seed0").exists()
    # Other bits than the recorded ones stop the fine-tuning before it starts.
    wrong = recorded | {"weights_sha256": "0" * 64}
    (results / "pretrain-3d_seed0.json").write_text(json.dumps(wrong))
    shutil.rmtree(out / "runs" / "pretrain-3d_seed0")
    with pytest.raises(RuntimeError, match="not the recorded 0000"):
        pretrain_run(protocol, folder, out, "3d", 0, 0, False, weights=True)
    # The rejected model is kept, and stays rejected when the driver is run again.
    assert (out / "runs" / "pretrain-3d_seed0" / "model" / "model.safetensors").exists()
    with pytest.raises(RuntimeError, match="not the recorded 0000"):
        pretrain_run(protocol, folder, out, "3d", 0, 0, False, weights=True)
    (results / "pretrain-3d_seed0.json").write_text(json.dumps(recorded))


def test_the_corpus_is_drawn_around_each_scene_in_the_fast_mode(tmp_path):
    corpus = PretrainProtocol.quick().corpus
    store_dir = store_of(tmp_path, corpus)
    record(corpus, store_dir, workers=0, progress=False)
    store = EpisodeStore(store_dir)
    assert set(store.index) == {"libero_spatial_task01_init00", "libero_object_task00_init00"}
    for name in store.index:
        with store.open(name) as reader:
            assert reader.metadata["render_mode"] == "fast" and reader.cameras == ["pv_0", "pv_1"]
            # The poses the renders used are the ones the episode records it drew.
            drawn = reader.metadata["views"]["pv_0"]
            pose = reader.frame("pv_0", 0)["cam_to_base"]
            base = -0.66 if "spatial" in name else -0.6  # the robot base's x in the world
            assert pose[0, 3] + base == pytest.approx(drawn[0], abs=1e-3)


def test_random_views_are_reproducible_and_within_their_ranges():
    views = RandomViews(count=3, seed=5)
    a, b = views.draw(LIBERO_TABLETOP_RIG, "ep"), views.draw(LIBERO_TABLETOP_RIG, "ep")
    assert a == b and a != views.draw(LIBERO_TABLETOP_RIG, "other")
    assert [v.name for v in a] == ["pv_0", "pv_1", "pv_2"]
    rig = LIBERO_TABLETOP_RIG
    many = [v for i in range(200) for v in views.draw(rig, f"ep{i}")]
    cx, cy, _ = rig.look_at
    azimuth = np.degrees([np.arctan2(v.position[1] - cy, v.position[0] - cx) for v in many])
    radius = np.array([np.hypot(v.position[0] - cx, v.position[1] - cy) for v in many])
    assert azimuth.min() >= -135 and azimuth.max() <= 135 and np.ptp(azimuth) > 250
    assert (radius >= 0.8 * rig.radius - 1e-9).all() and (radius <= 1.2 * rig.radius + 1e-9).all()
    assert all(40 <= v.fovy <= 50 for v in many)
    with pytest.raises(ValueError, match="azimuth_deg"):
        RandomViews(azimuth_deg=(10, -10))


def test_the_protocol_offsets_and_goals():
    protocol = PretrainProtocol()
    groups = protocol.view_groups()
    assert list(groups) == [0, 5, 10, 15, 30]
    assert set(groups[0]) == {f"mv_{a:03d}" for a in TRAIN_AZIMUTHS}
    assert set(groups[15]) == {"mv_015", "mv_045", "mv_075", "mv_105"}
    assert protocol.offset(345) == 15 and protocol.offset(125) == 5
    assert protocol_id(dataclasses.replace(protocol, seeds=(0,))) != protocol_id(protocol)
    with pytest.raises(ValueError, match="render as the corpus"):
        PretrainProtocol(target=dataclasses.replace(protocol.target, reflections=True))

    def cell(counts):
        k, n = sum(counts), 18 * len(counts)
        return {
            "per_seed": {str(i): [c, 18] for i, c in enumerate(counts)},
            "pc_success": 100 * k / n,
            "seed_mean": 100 * k / n,
        }

    cells = {
        "pretrained-3d": {"in_view": cell([15, 16, 14]), "cross_view": cell([9, 8, 10])},
        "pretrained-rgb": {"in_view": cell([8, 9, 7]), "cross_view": cell([2, 1, 3])},
        "scratch-3d": {"in_view": cell([10, 12, 11]), "cross_view": cell([1, 0, 1])},
        "scratch-rgb": {"in_view": cell([9, 8, 10]), "cross_view": cell([0, 0, 1])},
    }
    met = {name.split()[0]: result["met"] for name, result in goals(cells).items()}
    assert met == {"1": True, "2": True, "3": True, "4": True}
    cells["scratch-3d"]["in_view"] = cell([15, 16, 15])  # 3D from scratch as good: 1 and 4 fail
    met = {name.split()[0]: result["met"] for name, result in goals(cells).items()}
    assert met == {"1": False, "2": True, "3": True, "4": False}
    # Both pretrained arms at 0 cross-view at every seed: Welch's test is undefined (no
    # spread), but 3D is not above RGB, so goal 2 is not met rather than untestable.
    for name in cells:
        cells[name]["cross_view"] = cell([0, 0, 0])
    met = {name.split()[0]: result["met"] for name, result in goals(cells).items()}
    assert met == {"1": False, "2": False, "3": False, "4": False}
    cells["pretrained-3d"]["in_view"] = cell([17])  # above, but one seed: no Welch test
    assert goals(cells)["1 pretraining + 3D above 3D from scratch, in-view"]["met"] is None


def test_loss_windows_average_the_first_and_last_hundred_steps():
    from fourdvla.experiments.pretrain_report import loss_windows

    steps = list(range(10, 1001, 10))  # as logged: every 10th step
    curve = {"step": steps, "loss": [1000.0 - s for s in steps]}
    first, last = loss_windows(curve)
    assert first == pytest.approx(sum(1000 - s for s in range(10, 101, 10)) / 10)
    assert last == pytest.approx(sum(1000 - s for s in range(910, 1001, 10)) / 10)
    assert loss_windows({"step": [4], "loss": [1.5]}) == (1.5, 1.5)  # shorter than a window


def test_the_running_mean_is_the_mean_of_the_hundred_steps_up_to_each_logged_step():
    from fourdvla.experiments.pretrain_report import loss_windows, running_mean

    rng = np.random.default_rng(0)
    steps = list(range(10, 3001, 10))
    curve = {"step": steps, "loss": list(rng.uniform(1, 2, len(steps)))}
    step, mean = running_mean(curve)
    assert step[0] == 100 and step[-1] == 3000 and len(mean) == len(steps) - 9
    at = steps.index(2000)  # the steps 1910..2000, by hand
    assert mean[list(step).index(2000)] == pytest.approx(np.mean(curve["loss"][at - 9 : at + 1]))
    assert mean[-1] == pytest.approx(loss_windows(curve)[1])  # the last window, both ways
    assert running_mean({"step": [4], "loss": [1.5]})[1].tolist() == [1.5]


def test_run_hours_sum_each_stage_of_the_finished_runs():
    from fourdvla.experiments.pretrain_report import run_hours

    pretrainings = {"rgb": [{"train_s": 1800.0}], "3d": [{"train_s": 1800.0}, {"train_s": 3600.0}]}
    tuned = {40: {"scratch-rgb": [{"train_s": 600.0, "eval_s": 1200.0}]}, 10: {}}
    assert run_hours(pretrainings, tuned) == {
        "pretraining": {"runs": 3, "hours": 2.0},
        "fine-tuning": {"runs": 1, "hours": 600 / 3600},
        "test": {"runs": 1, "hours": 1200 / 3600},
    }


def test_the_pilot_report_reads_the_finished_runs_loss_curves(tmp_path):
    from fourdvla.experiments.pretrain import PilotProtocol, pilot_report
    from fourdvla.experiments.results import ResultsFolder

    protocol = PilotProtocol()
    steps = list(range(10, 2001, 10))
    losses = {"step": steps, "loss": [2.0 - s / 2000 for s in steps]}
    ResultsFolder(tmp_path, protocol, "pretrain-pilot").save(
        "tiny-rgb_seed100", {"preset": "tiny", "arm": "rgb", "losses": losses}
    )
    short = {"step": steps[:100], "loss": losses["loss"][:100]}  # to step 1000 only
    ResultsFolder(tmp_path, protocol, "pretrain-pilot").save(
        "small-3d_seed100", {"preset": "small", "arm": "3d", "losses": short}
    )
    summary = pilot_report(protocol, tmp_path)
    assert not summary["complete"] and summary["final_loss"]["tiny-rgb"] == 1.0
    rows = (tmp_path / "table.md").read_text().splitlines()
    assert rows[0] == "| run | step 1000 | step 2000 |"
    # each mark is the mean loss of the hundred steps up to it
    at = [np.mean([2.0 - s / 2000 for s in range(m - 90, m + 1, 10)]) for m in (1000, 2000)]
    assert rows[2] == f"| tiny-rgb | {at[0]:.3f} | {at[1]:.3f} |"
    assert rows[3] == f"| small-3d | {at[0]:.3f} | - |"
    assert (tmp_path / "pilot_loss.png").stat().st_size > 1000
