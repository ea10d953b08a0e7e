"""RGB-only DROID readers (``fourdvla.data.lerobot_v3``, ``fourdvla.data.rlds``): tiny
LeRobotDataset v3 and RLDS datasets built in tmp_path.

Every frame carries its index in its pixels: (R, G, B) = (10 + 4 * i, 60, camera constant), i the
frame's index in its mp4 (LeRobot) or episode (RLDS), so the tests can tell which frame was read,
whether the camera mapping is right and whether BGR was converted to RGB.
"""

import json
import sys

import numpy as np
import pytest
from lerobot_data import (
    CAMERAS,
    FPS,
    LEROBOT_PREPROCESSING,
    SIZE,
    build_lerobot,
    expected_selection,
    frames,
    states,
)

from fourdvla.data.lerobot_v3 import convert_lerobot_v3, decode_span
from fourdvla.data.rgb_only import REPORT_FILE, SkipEpisode
from fourdvla.data.rlds import convert_rlds
from fourdvla.data.store import EpisodeStore
from fourdvla.data.trajectory import Preprocessing


def test_lerobot_v3_converts_spans_of_shared_videos_and_skips_bad_episodes(tmp_path):
    truth = build_lerobot(tmp_path / "droid")
    store_root = tmp_path / "store"
    prep = LEROBOT_PREPROCESSING
    report = convert_lerobot_v3(tmp_path / "droid", store_root, prep, progress=False)

    assert report["written"] == 2 and report["present"] == 0 and report["skipped"] == 3
    assert report["reasons"] == {
        "more than 16 actions": 1,
        "video frames missing": 1,
        "video unreadable": 1,
    }
    assert report["dropped_too_long"] == 1
    status = {row["name"]: (row["status"], row["reason"]) for row in report["episodes"]}
    assert status == {
        "lerobot_000000": ("written", None),
        "lerobot_000001": ("written", None),
        "lerobot_000002": ("skipped", "more than 16 actions"),
        "lerobot_000003": ("skipped", "video frames missing"),
        "lerobot_000004": ("skipped", "video unreadable"),
    }
    assert json.loads((store_root / REPORT_FILE).read_text()) == report

    store = EpisodeStore(store_root)
    assert store.names() == ["lerobot_000000", "lerobot_000001"]
    selections = {ep: expected_selection(*truth[ep][:2], prep) for ep in (0, 1)}
    assert selections[1].stationary_removed == 5
    assert report["stationary_removed"] == 5
    assert report["downsampled_away"] == sum(s.downsampled_away for s in selections.values())
    assert report["downsampled_away"] == (16 - 11) + (15 - 11)
    for ep, instruction in ((0, "pick up the cup (column)"), (1, "open the drawer")):
        pose, gripper, first = truth[ep]
        selection = selections[ep]
        steps = selection.steps
        with store.open(f"lerobot_{ep:06d}") as reader:
            episode = reader.load()
        assert len(episode) == len(steps) == 10
        assert episode.instruction == instruction
        np.testing.assert_array_equal(episode.actions, selection.actions)
        np.testing.assert_allclose(episode.timestamps, steps / FPS, atol=1e-6)
        np.testing.assert_array_equal(episode.proprio[:, :6], pose[steps])
        np.testing.assert_array_equal(episode.proprio[:, 6], gripper[steps])
        assert set(episode.cameras) == set(CAMERAS)
        for name, blue in CAMERAS.items():
            cam = episode.cameras[name]
            assert cam["rgb"].shape == (10, 24, 40, 3)  # resized from 32 x 48
            assert not cam["depth"].any()
            assert cam["K"].shape == (10, 3, 3) and cam["K"][0, 0, 2] == 20.0
            np.testing.assert_array_equal(
                cam["cam_to_base"], np.broadcast_to(np.eye(4), (10, 4, 4))
            )
            # The frame read for each kept step is that step's frame of the shared mp4.
            want = np.stack([[10 + 4 * (first + s), 60, blue] for s in steps]).astype(float)
            got = cam["rgb"].reshape(10, -1, 3).astype(float)
            assert np.abs(got - want[:, None]).max() <= 2, name
        meta = episode.metadata
        assert meta["source"] == "lerobot v3" and meta["episode_index"] == ep
        assert meta["calibration"] == "none" and meta["depth"] == "missing"
        assert meta["robot"] == "franka_panda" and meta["control_hz"] == FPS
        assert meta["action_rotation"] == "euler_xyz"
        assert meta["stationary_removed"] == selection.stationary_removed
        assert meta["downsampled_away"] == selection.downsampled_away

    again = convert_lerobot_v3(tmp_path / "droid", store_root, prep, progress=False)
    assert again["written"] == 0 and again["present"] == 2 and again["skipped"] == 3
    assert len(EpisodeStore(store_root)) == 2


def test_lerobot_v3_missing_or_broken_info_json_raises_naming_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"dataset: .*nothing: no such folder"):
        convert_lerobot_v3(tmp_path / "nothing", tmp_path / "store", progress=False)
    (tmp_path / "nothing").mkdir()
    with pytest.raises(ValueError, match=r"meta/info\.json"):
        convert_lerobot_v3(tmp_path / "nothing", tmp_path / "store", progress=False)
    (tmp_path / "bad" / "meta").mkdir(parents=True)
    (tmp_path / "bad" / "meta" / "info.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"bad/meta/info\.json"):
        convert_lerobot_v3(tmp_path / "bad", tmp_path / "store", progress=False)
    (tmp_path / "bad" / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match=r"v2\.1"):
        convert_lerobot_v3(tmp_path / "bad", tmp_path / "store", progress=False)


# ---------------------------------------------------------------------------------------------
# RLDS

DROID_PATH = (
    "gs://bucket/r2d2-data-full/LAB/success/2023-07-07/Fri_Jul__7_09:42:23_2023/trajectory.h5"
)


def rlds_record(pose, gripper, instructions, file_path=""):
    """One DROID RLDS episode as TFDS writes it (step features flattened over the T steps)."""
    import cv2

    steps = len(pose)
    record = {
        "steps/observation/cartesian_position": (pose.reshape(-1), "float"),
        "steps/observation/gripper_position": (gripper, "float"),
        "steps/is_first": ([1] + [0] * (steps - 1), "int"),
        "episode_metadata/file_path": (file_path.encode(), "byte"),
        "episode_metadata/recording_folderpath": (b"", "byte"),
    }
    for key, text in instructions.items():
        record[f"steps/{key}"] = ([text.encode()] * steps, "byte")
    for name, key in (
        ("exterior_1", "exterior_image_1_left"),
        ("exterior_2", "exterior_image_2_left"),
        ("wrist", "wrist_image_left"),
    ):
        images = [
            cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes()
            for f in frames(steps, CAMERAS[name])
        ]
        record[f"steps/observation/{key}"] = (images, "byte")
    return record


def test_rlds_converts_tfrecord_shards(tmp_path):
    tfrecord = pytest.importorskip("tfrecord")
    folder = tmp_path / "droid" / "1.0.1"
    folder.mkdir(parents=True)
    (folder / "dataset_info.json").write_text("{}")  # not a shard: ignored
    (folder / "droid_101-val.tfrecord-00000-of-00001").write_bytes(b"not a tfrecord" * 4)
    truth = {
        "a": states(12, seed=10),
        "b": states(14, seed=11, still=(4, 7)),
        "c": states(30, seed=12),
    }
    shards = [folder / f"droid_101-train.tfrecord-0000{i}-of-00002" for i in range(2)]
    records = [
        [
            rlds_record(
                *truth["a"],
                {"language_instruction": "", "language_instruction_2": "put the marker in the cup"},
                DROID_PATH,
            ),
            rlds_record(*truth["b"], {"language_instruction": "fold the towel"}),
        ],
        [
            rlds_record(*truth["c"], {"language_instruction": "too long"}),
            rlds_record(
                *truth["a"],
                {"language_instruction": "put the marker in the cup"},
                DROID_PATH.replace("/success/", "/failure/"),
            ),
        ],
    ]
    for shard, contents in zip(shards, records, strict=True):
        writer = tfrecord.TFRecordWriter(str(shard))
        for record in contents:
            writer.write(record)
        writer.close()

    prep = Preprocessing(image_size=None, max_actions=20, downsample_to=None)
    store_root = tmp_path / "store"
    report = convert_rlds(folder, store_root, prep, progress=False)

    name_a = "rlds_bucket_r2d2-data-full_LAB_success_2023-07-07_Fri_Jul__7_09_42_23_2023_trajectory"
    name_b = "rlds_droid_101-train-00000-of-00002_000001"
    status = {row["name"]: (row["status"], row["reason"]) for row in report["episodes"]}
    assert status == {
        name_a: ("written", None),
        name_b: ("written", None),
        "rlds_droid_101-train-00001-of-00002_000000": ("skipped", "more than 20 actions"),
        name_a.replace("_success_", "_failure_"): ("skipped", "a failed demonstration"),
        "rlds_droid_101-val-00000-of-00001_unreadable": ("skipped", "tfrecord unreadable"),
    }
    assert report["written"] == 2 and report["skipped"] == 3 and report["dropped_too_long"] == 1
    assert report["reasons"] == {
        "more than 20 actions": 1,
        "a failed demonstration": 1,
        "tfrecord unreadable": 1,
    }
    assert report["stationary_removed"] == 3 and report["downsampled_away"] == 0
    assert json.loads((store_root / REPORT_FILE).read_text()) == report

    store = EpisodeStore(store_root)
    for name, key, instruction in (
        (name_a, "a", "put the marker in the cup"),
        (name_b, "b", "fold the towel"),
    ):
        pose, gripper = truth[key]
        selection = expected_selection(pose, gripper, prep)
        steps = selection.steps
        with store.open(name) as reader:
            episode = reader.load()
        assert episode.instruction == instruction
        np.testing.assert_array_equal(episode.actions, selection.actions)
        np.testing.assert_array_equal(episode.proprio, np.c_[pose, gripper][steps])
        np.testing.assert_allclose(episode.timestamps, steps / 15.0)
        assert set(episode.cameras) == set(CAMERAS)
        for cam_name, blue in CAMERAS.items():
            cam = episode.cameras[cam_name]
            assert cam["rgb"].shape == (len(steps), *SIZE, 3)  # image_size None: not resized
            np.testing.assert_array_equal(cam["rgb"], frames(len(pose), blue)[steps])  # RGB order
            assert not cam["depth"].any()
        assert episode.metadata["source"] == "rlds"
        assert episode.metadata["depth"] == "missing"
        assert episode.metadata["action_rotation"] == "euler_xyz"
        assert episode.metadata["stationary_removed"] == selection.stationary_removed
    assert expected_selection(*truth["b"], prep).stationary_removed == 3
    with store.open(name_a) as reader:
        assert reader.metadata["file_path"] == DROID_PATH

    again = convert_rlds(shards, store_root, prep, progress=False)
    assert again["written"] == 0 and again["present"] == 2 and again["skipped"] == 2
    failures = convert_rlds(shards, tmp_path / "all", prep, progress=False, successes_only=False)
    assert failures["written"] == 3  # with --include-failures the failed one is converted too


def test_a_span_ending_at_the_next_episodes_first_frame_is_refused(tmp_path):
    # In a shared file the frame at to_timestamp is the next episode's first one.
    with pytest.raises(SkipEpisode, match="video span too short"):
        decode_span(tmp_path / "shared.mp4", np.array([0.0, 0.1, 0.2]), to_timestamp=0.2, fps=10)


def test_rlds_without_tfrecord_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tfrecord", None)
    with pytest.raises(ImportError, match=r"fourdvla\[rlds\]"):
        convert_rlds(tmp_path, tmp_path / "store", progress=False)
