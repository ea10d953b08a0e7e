"""Any LeRobotDataset v3 into the store (``fourdvla.data.lerobot_v3`` with a
``fourdvla.data.lerobot_layout``): tiny datasets in LIBERO's layout (its own actions and state,
a depth video and a depth column, a cameras file) and in DROID's (calibrated), written with
pyarrow and PyAV in tmp_path; Hub ids read from a prepared Hugging Face cache, offline.

Each frame says where it came from: (R, G, B) = (10 + 4 * i, 60 on the left half and 160 on the
right, camera constant), i the frame's index in its mp4, so the tests tell which frame was read
and whether it was flipped."""

import importlib
import json
import os
import shutil
from contextlib import contextmanager
from dataclasses import replace

import numpy as np
import pytest
import yaml
from huggingface_hub import constants
from lerobot_data import LEROBOT_PREPROCESSING, build_lerobot

from fourdvla.calibration import EndEffector
from fourdvla.data.lerobot_layout import LIBERO, LeRobotLayout, load_layout
from fourdvla.data.lerobot_v3 import convert_lerobot_v3
from fourdvla.data.store import EpisodeStore
from fourdvla.train import get_recipe, train

pytest.importorskip("av", reason="needs the droid extra")
FPS = 10
SIZE = (24, 32)  # (height, width) of the dataset's frames
LIBERO_KEYS = {
    "agentview": "observation.images.image",
    "robot0_eye_in_hand": "observation.images.wrist_image",
}
BLUE = {"agentview": 40, "robot0_eye_in_hand": 200}
DEPTH_VIDEO, DEPTH_COLUMN = "observation.images.depth", "observation.depth.wrist"
EPISODES = {0: (6, "put the bowl on the plate"), 1: (5, "open the top drawer")}  # one file
FRONT_POSE = [[0, -1, 0, 0.1], [-0.6, 0, -0.8, 0.2], [0.8, 0, -0.6, 1.2], [0, 0, 0, 1]]
WRIST_ON_HAND = [[1, 0, 0, 0.0], [0, 1, 0, 0.05], [0, 0, 1, 0.02], [0, 0, 0, 1]]


def coded_frames(count: int, blue: int, first: int = 0) -> np.ndarray:
    out = np.empty((count, *SIZE, 3), np.uint8)
    for k in range(count):
        out[k] = (10 + 4 * (first + k), 60, blue)
        out[k, :, SIZE[1] // 2 :, 1] = 160
    return out


def millimetres(count: int, first: int = 0, base: int = 500) -> np.ndarray:
    """(count, H, W) uint16 depth: frame index in the hundreds, a ramp from left to right."""
    ramp = np.arange(SIZE[1], dtype=np.uint16)[None, None]
    index = (first + np.arange(count, dtype=np.uint16))[:, None, None]
    return np.broadcast_to(base + 100 * index + ramp, (count, *SIZE)).astype(np.uint16)


def write_video(path, frames: np.ndarray, depth: bool = False) -> None:
    """Lossless: H.264 RGB for colour, FFV1 16-bit grayscale for depth."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    codec, form = ("ffv1", "gray16le") if depth else ("libx264rgb", "rgb24")
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=FPS)
        stream.width, stream.height, stream.pix_fmt = SIZE[1], SIZE[0], form
        if not depth:
            stream.options = {"crf": "0", "g": "3"}
        for image in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format=form)):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def episode_truth(ep: int, count: int):
    rng = np.random.default_rng(ep)
    actions = rng.uniform(-1, 1, (count, 7)).astype(np.float32)
    actions[:, 6] = np.where(np.arange(count) % 2, 1.0, -1.0)  # LIBERO: -1 open, +1 closed
    t = np.arange(count)[:, None]
    state = np.concatenate(
        [0.4 + 0.01 * t, 0.02 * t, 0.9 + 0 * t, 0.1 * t, 0.05 + 0 * t, 0.3 + 0 * t, 0 * t, 0 * t], 1
    ).astype(np.float32)
    return actions, state


def build_libero(root) -> dict:
    """A LeRobotDataset v3.0 in the layout of LeRobot's LIBERO datasets, with a depth video for
    the front camera and a depth column for the wrist one."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info = {
        "codebase_version": "v3.0",
        "fps": FPS,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            **{key: {"dtype": "video", "shape": [*SIZE, 3]} for key in LIBERO_KEYS.values()},
            DEPTH_VIDEO: {"dtype": "video", "shape": [*SIZE, 1]},
            DEPTH_COLUMN: {"dtype": "uint16", "shape": list(SIZE)},
            "action": {"dtype": "float32", "shape": [7]},
            "observation.state": {"dtype": "float32", "shape": [8]},
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    truth, columns, meta, first = {}, {}, [], 0
    for ep, (count, task) in EPISODES.items():
        actions, state = episode_truth(ep, count)
        truth[ep] = (actions, state, first)
        for key, values in (
            ("episode_index", [ep] * count),
            ("frame_index", list(range(count))),
            ("index", list(range(first, first + count))),
            ("timestamp", list(np.arange(count) / FPS)),
            ("action", actions.tolist()),
            ("observation.state", state.tolist()),
            (DEPTH_COLUMN, millimetres(count, first, base=300).tolist()),
        ):
            columns.setdefault(key, []).extend(values)
        row = {"episode_index": ep, "tasks": [task], "length": count}
        row |= {"data/chunk_index": 0, "data/file_index": 0}
        for key in [*LIBERO_KEYS.values(), DEPTH_VIDEO]:
            row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0}
            row |= {f"videos/{key}/from_timestamp": first / FPS}
            row |= {f"videos/{key}/to_timestamp": (first + count) / FPS}
        meta.append(row)
        first += count
    columns["timestamp"] = pa.array(columns["timestamp"], pa.float32())
    columns["action"] = pa.array(columns["action"], pa.list_(pa.float32(), 7))
    columns[DEPTH_COLUMN] = pa.array(columns[DEPTH_COLUMN], pa.list_(pa.list_(pa.uint16())))
    data = root / info["data_path"].format(chunk_index=0, file_index=0)
    data.parent.mkdir(parents=True)
    pq.write_table(pa.table(columns), data)
    episodes = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    episodes.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(meta), episodes)
    video = info["video_path"]
    for name, key in LIBERO_KEYS.items():
        path = root / video.format(video_key=key, chunk_index=0, file_index=0)
        write_video(path, coded_frames(first, BLUE[name]))
    depth = root / video.format(video_key=DEPTH_VIDEO, chunk_index=0, file_index=0)
    write_video(depth, millimetres(first), depth=True)
    return truth


def cameras_file(path, wrist: bool = True):
    """A ``serve --cameras`` file: the front camera fixed (K for an image twice the size), the
    wrist camera on the hand, the state's rotation an axis-angle vector."""
    cameras = {
        "agentview": {
            "image_size": [2 * SIZE[0], 2 * SIZE[1]],
            "K": [[40.0, 0, 32.0], [0, 40.0, 24.0], [0, 0, 1]],
            "cam_to_base": FRONT_POSE,
        }
    }
    if wrist:
        cameras["robot0_eye_in_hand"] = {
            "image_size": list(SIZE),
            "K": [[20.0, 0, 16.0], [0, 20.0, 12.0], [0, 0, 1]],
            "cam_to_ee": WRIST_ON_HAND,
        }
    path.write_text(yaml.safe_dump({"cameras": cameras, "end_effector": {"rotation": "rotvec"}}))
    return path


def rgbd_layout(tmp_path) -> LeRobotLayout:
    return replace(
        LIBERO,
        depth={"agentview": DEPTH_VIDEO, "robot0_eye_in_hand": DEPTH_COLUMN},
        calibration=str(cameras_file(tmp_path / "cams.yaml")),
    )


def test_a_libero_layout_dataset_converts_with_its_actions_depth_and_calibration(tmp_path):
    truth = build_libero(tmp_path / "libero")
    report = convert_lerobot_v3(
        tmp_path / "libero", tmp_path / "store", layout=rgbd_layout(tmp_path), progress=False
    )
    assert report["written"] == 2 and report["skipped"] == 0, report["episodes"]
    store = EpisodeStore(tmp_path / "store")
    for ep, (count, task) in EPISODES.items():
        actions, state, first = truth[ep]
        with store.open(f"lerobot_{ep:06d}") as reader:
            episode = reader.load()
        assert episode.instruction == task and len(episode) == count
        np.testing.assert_array_equal(episode.actions[:, :6], actions[:, :6])
        np.testing.assert_array_equal(episode.actions[:, 6], (actions[:, 6] + 1) / 2)
        np.testing.assert_array_equal(episode.proprio, state)
        np.testing.assert_allclose(episode.timestamps, np.arange(count) / FPS, atol=1e-6)
        for name, blue in BLUE.items():
            cam = episode.cameras[name]
            # Flipped left to right: the right half's green is on the left now.
            want = coded_frames(count, blue, first)[:, :, ::-1]
            assert np.abs(cam["rgb"].astype(int) - want).max() <= 2, name
        front, wrist = episode.cameras["agentview"], episode.cameras["robot0_eye_in_hand"]
        np.testing.assert_allclose(
            front["depth"], millimetres(count, first)[:, :, ::-1] / 1e3, atol=1e-6
        )
        np.testing.assert_allclose(
            wrist["depth"], millimetres(count, first, 300)[:, :, ::-1] / 1e3, atol=1e-6
        )
        # K scaled from the calibrated 48 x 64 to the 24 x 32 images; the front camera fixed,
        # the wrist one where the hand is at each step.
        np.testing.assert_allclose(front["K"][0], [[20, 0, 16], [0, 20, 12], [0, 0, 1]])
        np.testing.assert_allclose(front["cam_to_base"], np.broadcast_to(FRONT_POSE, (count, 4, 4)))
        hand = [EndEffector("rotvec").pose(s) @ np.array(WRIST_ON_HAND) for s in state]
        np.testing.assert_allclose(wrist["cam_to_base"], np.stack(hand), atol=1e-6)
        meta = episode.metadata
        assert meta["action_units"] == "LIBERO OSC_POSE controller units"
        assert meta["action_rotation"] == "rotvec" and meta["gripper_range"] == [-1.0, 1.0]
        assert meta["action_key"] == "action" and meta["state_key"] == "observation.state"
        assert meta["image_flip"] == "horizontal" and meta["control_hz"] == FPS
        assert meta["calibration"]["cameras"] == {
            "agentview": "fixed",
            "robot0_eye_in_hand": "eye-in-hand",
        }
        assert meta["depth"] == {"agentview": DEPTH_VIDEO, "robot0_eye_in_hand": DEPTH_COLUMN}
        assert meta["camera_keys"] == LIBERO_KEYS and "placeholder_fovy_deg" not in meta

    # Training reads it: the demo recipe's views are LIBERO's, its depth and poses lift points.
    recipe = get_recipe("demo-cpu").override(["max_steps=2", "batch_size=4", "num_workers=0"])
    summary = train(recipe, tmp_path / "store", tmp_path / "run", progress=False)
    assert summary["steps"] == 2 and summary["samples"] == 11
    card = (tmp_path / "run" / "model" / "README.md").read_text()
    assert "LIBERO OSC_POSE controller units" in card and "rotvec" in card


def test_without_depth_or_calibration_the_episodes_say_they_are_rgb_only(tmp_path):
    build_libero(tmp_path / "libero")
    report = convert_lerobot_v3(
        tmp_path / "libero", tmp_path / "store", layout=LIBERO, progress=False
    )
    assert report["written"] == 2
    with EpisodeStore(tmp_path / "store").open("lerobot_000001") as reader:
        episode = reader.load()
    assert episode.metadata["calibration"] == "none" and episode.metadata["depth"] == "missing"
    assert episode.metadata["placeholder_fovy_deg"] == 70.0
    for cam in episode.cameras.values():
        assert not cam["depth"].any() and cam["rgb"].shape == (5, *SIZE, 3)
        np.testing.assert_array_equal(cam["cam_to_base"], np.broadcast_to(np.eye(4), (5, 4, 4)))


def test_a_droid_layout_dataset_takes_a_cameras_file(tmp_path):
    build_lerobot(tmp_path / "droid")
    cams = {
        "exterior_1": {
            "image_size": [24, 40],
            "K": [[30.0, 0, 20], [0, 30, 12], [0, 0, 1]],
            "cam_to_base": FRONT_POSE,
        },
        "wrist": {
            "image_size": [24, 40],
            "K": [[15.0, 0, 20], [0, 15, 12], [0, 0, 1]],
            "cam_to_ee": WRIST_ON_HAND,
        },
    }
    path = tmp_path / "droid_cams.yaml"
    path.write_text(yaml.safe_dump({"cameras": cams}))  # end effector: DROID's euler_xyz pose
    layout = LeRobotLayout(calibration=str(path))
    report = convert_lerobot_v3(
        tmp_path / "droid", tmp_path / "store", LEROBOT_PREPROCESSING, layout, progress=False
    )
    assert report["written"] == 2
    with EpisodeStore(tmp_path / "store").open("lerobot_000000") as reader:
        episode = reader.load()
    kinds = episode.metadata["calibration"]["cameras"]
    assert kinds == {"exterior_1": "fixed", "exterior_2": "none", "wrist": "eye-in-hand"}
    assert (
        episode.metadata["depth"] == "missing"
        and episode.metadata["action_rotation"] == "euler_xyz"
    )
    cams = episode.cameras
    np.testing.assert_allclose(cams["exterior_1"]["K"][0], [[30, 0, 20], [0, 30, 12], [0, 0, 1]])
    np.testing.assert_allclose(cams["exterior_1"]["cam_to_base"][3], FRONT_POSE)
    hand = EndEffector("euler_xyz").pose(episode.proprio[3]) @ np.array(WRIST_ON_HAND)
    np.testing.assert_allclose(cams["wrist"]["cam_to_base"][3], hand, atol=1e-6)


def test_a_layout_the_dataset_cannot_give_is_refused_before_reading(tmp_path):
    build_libero(tmp_path / "libero")

    def convert(layout):
        convert_lerobot_v3(tmp_path / "libero", tmp_path / "store", layout=layout, progress=False)

    with pytest.raises(ValueError, match=r"cameras: \['observation.images.front'\] are not video"):
        convert(replace(LIBERO, cameras={"agentview": "observation.images.front"}))
    with pytest.raises(ValueError, match=r"action: 'observation.state' has shape \[8\]"):
        convert(replace(LIBERO, action="observation.state"))
    with pytest.raises(ValueError, match=r"features: the dataset has no \['observation.joints'\]"):
        convert(replace(LIBERO, state="observation.joints"))
    with pytest.raises(ValueError, match="depth: lifting depth to 3D needs"):
        replace(LIBERO, depth={"agentview": DEPTH_VIDEO})
    front_only = str(cameras_file(tmp_path / "front.yaml", wrist=False))
    with pytest.raises(ValueError, match=r"depth: \['robot0_eye_in_hand'\] have no calibration"):
        convert(replace(rgbd_layout(tmp_path), calibration=front_only))
    with pytest.raises(
        ValueError, match=r"state: the eye-in-hand cameras \['robot0_eye_in_hand'\]"
    ):
        convert(replace(rgbd_layout(tmp_path), state="", depth={"agentview": DEPTH_VIDEO}))
    with pytest.raises(ValueError, match="action_rotation: 'quaternion' is not one of"):
        replace(LIBERO, action_rotation="quaternion")
    assert not (tmp_path / "store").exists()


def test_a_layout_file_names_its_base_and_fields(tmp_path):
    cams = cameras_file(tmp_path / "cams.yaml")
    path = tmp_path / "layout.yaml"
    path.write_text(
        yaml.safe_dump(
            {"base": "libero", "calibration": str(cams), "depth": {"agentview": DEPTH_VIDEO}}
        )
    )
    layout = load_layout(path)
    assert layout == replace(LIBERO, calibration=str(cams), depth={"agentview": DEPTH_VIDEO})
    assert load_layout("libero") is LIBERO
    path.write_text(yaml.safe_dump({"base": "libero", "camera": {}}))
    with pytest.raises(ValueError, match=r"unknown fields \['camera'\]"):
        load_layout(path)
    with pytest.raises(ValueError, match="'aloha' is not one of"):
        load_layout("aloha")


@contextmanager
def offline(cache):
    """HF_HUB_OFFLINE=1 and HF_HUB_CACHE=``cache``, read again as a new process would."""
    saved = {name: os.environ.get(name) for name in ("HF_HUB_OFFLINE", "HF_HUB_CACHE")}
    os.environ.update(HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(cache))
    importlib.reload(constants)
    try:
        yield cache
    finally:
        for name, value in saved.items():
            os.environ.pop(name) if value is None else os.environ.update({name: value})
        importlib.reload(constants)


def test_a_hub_dataset_id_reads_the_cache_offline(tmp_path):
    build_libero(tmp_path / "libero")
    # As huggingface_hub lays out a dataset's snapshot: datasets--org--name, a ref, the files.
    repo = tmp_path / "hf_cache" / "datasets--org--libero_mini"
    commit = "0123456789abcdef0123456789abcdef01234567"
    shutil.copytree(tmp_path / "libero", repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    with offline(tmp_path / "hf_cache"):
        report = convert_lerobot_v3(
            "org/libero_mini", tmp_path / "store", layout=LIBERO, progress=False
        )
        assert report["written"] == 2
        with EpisodeStore(tmp_path / "store").open("lerobot_000000") as reader:
            assert reader.metadata["dataset"] == "org/libero_mini"
        with pytest.raises(FileNotFoundError) as error:
            convert_lerobot_v3("org/absent", tmp_path / "other", layout=LIBERO, progress=False)
    message = str(error.value)
    assert message.startswith("dataset: no such folder 'org/absent', and revision 'main'")
    assert f"not in the Hugging Face cache {tmp_path / 'hf_cache'}" in message
    assert "hf download org/absent --repo-type dataset" in message
