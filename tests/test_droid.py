"""DROID raw conversion on episodes in DROID's layout rendered in LIBERO, with known truth."""

import json
import shutil

import h5py
import numpy as np
import pytest

pytest.importorskip("libero")
pytest.importorskip("av")

from fourdvla.data.droid import DroidConversion, convert_droid
from fourdvla.data.shards import ShardStream, read_manifest, verify
from fourdvla.data.stereo import StereoMatcher, depth_error, stereo_depth
from fourdvla.data.store import EpisodeStore
from fourdvla.data.trajectory import Preprocessing
from fourdvla.geometry import resize_depth
from fourdvla.synthetic_droid import DroidLayoutEpisode, DroidLayoutWriter, write_video

SIZE = (126, 224)  # per eye, (height, width)
CONFIG = DroidConversion(preprocessing=Preprocessing(image_size=(84, 140)))
SERIALS = ("21000001", "21000002", "13000003")


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """Three raw episodes (one with a stationary run) and their calibration folder."""
    root = tmp_path_factory.mktemp("droid")
    writer = DroidLayoutWriter(
        DroidLayoutEpisode(height=SIZE[0], width=SIZE[1], stride=6, max_steps=6, hold=(2, 3))
    )
    folders = []
    try:
        for i in range(3):
            folder = root / "raw" / "SIM" / "success" / "2026-12-12" / f"ep{i}"
            folders.append(writer.write(folder, root / "calibration"))
            if i == 0:  # the others without the stationary run
                writer.config = DroidLayoutEpisode(
                    height=SIZE[0], width=SIZE[1], stride=6, max_steps=6, init_state=1
                )
    finally:
        writer.close()
    return root, folders


def truth(folder):
    return np.load(folder / "fourdvla_truth.npz")


def test_stereo_depth_against_the_renderer(release):
    _, folders = release
    import av

    errors = {}
    for serial, baseline, nearest in (("21000001", 0.12, 0.3), ("13000003", 0.063, 0.08)):
        video = folders[0] / "recordings" / "MP4" / f"{serial}-stereo.mp4"
        frames = [f.to_ndarray(format="rgb24") for f in av.open(str(video)).decode(video=0)]
        t = truth(folders[0])
        matcher = StereoMatcher(min_depth=nearest)
        fx = t[f"{serial}_K"][0][0, 0]
        stats = [
            depth_error(
                stereo_depth(f[:, : SIZE[1]], f[:, SIZE[1] :], fx, baseline, matcher),
                t[f"{serial}_depth"][i],
            )
            for i, f in enumerate(frames)
        ]
        errors[serial] = {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}
    # At 224 x 126 a disparity pixel is coarse; the benchmark reports the 448 x 252 figures.
    assert errors["21000001"]["median_m"] < 0.04 and errors["21000001"]["valid_fraction"] > 0.6
    assert errors["13000003"]["median_m"] < 0.01 and errors["13000003"]["valid_fraction"] > 0.5


def test_stereo_rejects_unequal_frames_and_marks_no_match_missing():
    flat = np.full((40, 80, 3), 128, np.uint8)  # no texture: nothing to match
    depth = stereo_depth(flat, flat, 100.0, 0.1)
    assert (depth == 0).mean() > 0.9 and np.isfinite(depth).all()
    with pytest.raises(ValueError, match="unequal size"):
        stereo_depth(flat, flat[:, :60], 100.0, 0.1)


def test_near_surfaces_beyond_the_search_cap_are_matched_at_a_smaller_scale():
    # A textured plane 0.2 m from a 6.3 cm pair with fx 1000 px is 315 px of disparity, past
    # the 256 px cap: the pair is matched at half size instead of being matched wrongly.
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (12, 160, 3), dtype=np.uint8)
    left = np.repeat(np.repeat(texture, 8, axis=0), 8, axis=1)  # (96, 1280)
    right = np.roll(left, -315, axis=1)  # left pixel u is right pixel u - 315
    matcher = StereoMatcher(min_depth=0.15, max_depth=1.5)
    assert matcher.scale(1000.0, 0.063) == 2
    depth = stereo_depth(left, right, 1000.0, 0.063, matcher)
    assert depth.shape == (96, 1280)
    seen = depth[:, 400:]  # columns whose match lies inside the right image
    valid = seen > 0
    assert valid.mean() > 0.8
    np.testing.assert_allclose(np.median(seen[valid]), 0.2, rtol=0.02)


def test_conversion_calibration_depth_and_preprocessing(release, tmp_path):
    root, folders = release
    out = tmp_path / "shards"
    report = convert_droid(
        root / "raw", out, CONFIG, root / "calibration", episodes_per_shard=2, progress=False
    )
    assert report["written"] == 3 and report["skipped"] == 0 and report["complete"]
    assert report["stationary_removed"] == 3  # the held state of episode 0
    assert verify(out) == []
    manifest = read_manifest(out)
    assert [s["name"] for s in manifest["shards"]] == ["shard-00000", "shard-00001"]

    store = EpisodeStore(out / "shard-00000")
    with store.open("SIM_success_2026-12-12_ep0") as reader:
        episode = reader.load()
    t = truth(folders[0])
    assert len(episode) == 5  # 9 rendered states less 3 held, minus the last (no target)
    assert episode.metadata["action_rotation"] == "euler_xyz"
    sources = episode.metadata["calibration"]
    assert sources["exterior_1"]["extrinsics"] == "cam2base_extrinsics.json"
    assert sources["wrist"]["extrinsics"].startswith("trajectory.h5 gripper offset")
    kept = [0, 1, 2, 6, 7]  # rendered steps kept (3, 4, 5 repeat step 2; 8 is the last target)
    for camera, serial in zip(("exterior_1", "exterior_2", "wrist"), SERIALS, strict=True):
        cam = episode.cameras[camera]
        np.testing.assert_allclose(cam["cam_to_base"], t[f"{serial}_cam_to_base"][kept], atol=1e-5)
        K = t[f"{serial}_K"][0].copy()
        K[:2] *= np.array([[140 / 224], [84 / 126]])
        np.testing.assert_allclose(cam["K"][0], K, atol=1e-6)
        true_depth = resize_depth(t[f"{serial}_depth"][kept], (84, 140))
        err = depth_error(cam["depth"], true_depth)
        assert err["median_m"] < 0.05 and err["valid_fraction"] > 0.5, (camera, err)
    actions = episode.actions
    pose = t["ee_pose"][[*kept, 8]]
    np.testing.assert_allclose(actions[:, :3], np.diff(pose[:, :3], axis=0), atol=1e-5)

    # Without the improved extrinsics the noisy per-step ones are used, and said so.
    intrinsics_only = tmp_path / "intrinsics_only"
    intrinsics_only.mkdir()
    shutil.copy(root / "calibration" / "intrinsics.json", intrinsics_only)
    plain = convert_droid(
        root / "raw", tmp_path / "plain", CONFIG, intrinsics_only, limit=1, progress=False
    )
    assert plain["written"] == 1
    with EpisodeStore(tmp_path / "plain" / "shard-00000").open("SIM_success_2026-12-12_ep0") as r:
        noisy = r.load()
    assert noisy.metadata["calibration"]["exterior_1"]["extrinsics"] == "trajectory.h5"
    offset = noisy.cameras["exterior_1"]["cam_to_base"][0] - t["21000001_cam_to_base"][0]
    assert np.abs(offset[:3, 3]).max() > 1e-3


def test_the_other_calibration_forms(release, tmp_path):
    # The superset file, a 4 x 4 entry, a right-camera-only entry and an episode's own
    # intrinsics.json: each found, used and named.
    from scipy.spatial.transform import Rotation

    from fourdvla.synthetic_droid import EXTERIOR_BASELINE, pose6

    root, folders = release
    folder = tmp_path / "raw" / "SIM" / "success" / "2026-12-12" / "ep1"
    shutil.copytree(folders[1], folder)
    uuid = json.loads(next(folder.glob("metadata_*.json")).read_text())["uuid"]
    t = truth(folders[1])
    ext1, ext2 = (t[f"{serial}_cam_to_base"][0] for serial in SERIALS[:2])
    ext2_right = ext2.copy()
    ext2_right[:3, 3] += EXTERIOR_BASELINE * ext2[:3, 0]  # the right eye, 12 cm along its +x
    calibration = tmp_path / "calibration"
    calibration.mkdir()
    superset = {
        uuid: {SERIALS[0]: ext1.tolist(), f"{SERIALS[1]}_right": pose6(ext2_right).tolist()}
    }
    (calibration / "cam2base_extrinsic_superset.json").write_text(json.dumps(superset))
    published = json.loads((root / "calibration" / "intrinsics.json").read_text())[uuid]
    (folder / "intrinsics.json").write_text(json.dumps(published))

    config = DroidConversion(
        preprocessing=CONFIG.preprocessing, cameras=("exterior_1", "exterior_2")
    )
    report = convert_droid(tmp_path / "raw", tmp_path / "out", config, calibration, progress=False)
    assert report["written"] == 1, report["reasons"]
    store = EpisodeStore(tmp_path / "out" / "shard-00000")
    with store.open(store.names()[0]) as reader:
        episode = reader.load()
    sources = episode.metadata["calibration"]
    assert sources["exterior_1"]["extrinsics"] == "cam2base_extrinsic_superset.json"
    assert sources["exterior_2"]["extrinsics"] == "cam2base_extrinsic_superset.json (right camera)"
    assert sources["exterior_1"]["intrinsics"] == "episode intrinsics.json"
    np.testing.assert_allclose(episode.cameras["exterior_1"]["cam_to_base"][0], ext1, atol=1e-6)
    # Moved to the left eye with the h5's own (noisy) left-right offset: within millimetres.
    moved = episode.cameras["exterior_2"]["cam_to_base"][0]
    assert np.abs(moved[:3, 3] - ext2[:3, 3]).max() < 5e-3
    assert Rotation.from_matrix(moved[:3, :3] @ ext2[:3, :3].T).magnitude() < 1e-2


def test_resume_after_interruption(release, tmp_path):
    root, _ = release
    out = tmp_path / "shards"
    args = (root / "raw", out, CONFIG, root / "calibration")
    convert_droid(*args, episodes_per_shard=2, progress=False)
    before = read_manifest(out)
    # A crash in shard 1 before its shard.json, and a half-written episode file.
    (out / "shard-00001" / "shard.json").unlink()
    victim = next((out / "shard-00001" / "episodes").glob("*.h5"))
    victim.rename(victim.with_name(victim.name + ".partial"))
    report = convert_droid(*args, episodes_per_shard=2, progress=False)
    assert report["written"] == 1 and report["present"] == 2
    assert read_manifest(out)["episodes"] == before["episodes"] == 3
    assert verify(out) == []
    with pytest.raises(ValueError, match="other settings"):
        convert_droid(*args, episodes_per_shard=1, progress=False)


def test_bad_episodes_are_skipped_with_reasons(release, tmp_path):
    root, folders = release
    raw = tmp_path / "raw"
    names = ["truncated", "no_video", "unknown_serial", "not_rigid", "unequal", "failed"]
    names += ["short_offset", "good"]
    for name in names:
        shutil.copytree(folders[1], raw / name)
    calibration = tmp_path / "calibration"
    shutil.copytree(root / "calibration", calibration)
    tables = {
        f: json.loads((calibration / f).read_text())
        for f in ("intrinsics.json", "cam2base_extrinsics.json")
    }
    uuid = json.loads(next(folders[1].glob("metadata_*.json")).read_text())["uuid"]
    for name in names:  # each copy is its own episode for the calibration files
        meta_path = next((raw / name).glob("metadata_*.json"))
        meta = json.loads(meta_path.read_text())
        meta["uuid"] = f"{uuid}_{name}"
        if name == "unknown_serial":
            meta["ext2_cam_serial"] = "99999999"
        if name == "failed":
            meta["success"] = False
        meta_path.write_text(json.dumps(meta))
        for table in tables.values():
            table[meta["uuid"]] = dict(table[uuid])
    bad_pose = np.eye(4)
    bad_pose[:3, :3] *= 1.5
    tables["cam2base_extrinsics.json"][f"{uuid}_not_rigid"][SERIALS[0]] = bad_pose.tolist()
    for file, table in tables.items():
        (calibration / file).write_text(json.dumps(table))
    data = (raw / "truncated" / "trajectory.h5").read_bytes()
    (raw / "truncated" / "trajectory.h5").write_bytes(data[: len(data) // 3])
    (raw / "no_video" / "recordings" / "MP4" / f"{SERIALS[1]}-stereo.mp4").unlink()
    with h5py.File(raw / "short_offset" / "trajectory.h5", "r+") as f:
        key = f"observation/camera_extrinsics/{SERIALS[2]}_left_gripper_offset"
        offset = f[key][:]
        del f[key]
        f[key] = offset[:-1]
    mp4 = raw / "unequal" / "recordings" / "MP4"
    (mp4 / f"{SERIALS[2]}-stereo.mp4").unlink()
    with h5py.File(raw / "unequal" / "trajectory.h5", "r") as f:
        steps = len(f["observation/robot_state/cartesian_position"])
    frames = np.random.default_rng(0).integers(0, 255, (steps, 64, 96, 3), dtype=np.uint8)
    write_video(mp4 / f"{SERIALS[2]}_left.mp4", frames)
    write_video(mp4 / f"{SERIALS[2]}_right.mp4", frames[:, :, :80])

    report = convert_droid(
        raw, tmp_path / "out", CONFIG, calibration, workers=2, episodes_per_shard=2, progress=False
    )
    status = {r["source"].rsplit("/", 1)[-1]: r for r in report["rows"]}
    assert status["good"]["status"] == "written" and report["written"] == 1
    assert (
        "truncated" in status["truncated"]["reason"]
        or "unreadable" in status["truncated"]["reason"]
    )
    assert "no stereo recording" in status["no_video"]["reason"]
    assert "99999999" in status["unknown_serial"]["reason"]
    assert "not rigid" in status["not_rigid"]["reason"]
    assert "unequal size" in status["unequal"]["reason"]
    assert "a failed demonstration" in status["failed"]["reason"]
    assert f"gripper offset of {SERIALS[2]} has" in status["short_offset"]["reason"]
    assert report["skipped"] == 7 and sum(report["reasons"].values()) == 7
    assert json.loads((tmp_path / "out" / "conversion_report.json").read_text())["skipped"] == 7


def test_stream_gives_each_rank_its_own_shards_and_trains(release, tmp_path):
    import torch
    from helpers import small_model

    from fourdvla.train import get_recipe, train

    root, _ = release
    out = tmp_path / "shards"
    args = (root / "raw", out, CONFIG, root / "calibration")
    convert_droid(*args, episodes_per_shard=1, progress=False)
    processor = small_model(views=("exterior_1",)).processor
    streams = [
        ShardStream(out, processor, rank=r, world_size=2, shuffle_buffer=4) for r in range(2)
    ]
    assert streams[0].shards == ["shard-00000", "shard-00002"] and streams[1].shards == [
        "shard-00001"
    ]
    # Rank 0 holds 8 + 5 samples, rank 1 holds 5: both yield 5 per epoch.
    assert len(streams[0]) == len(streams[1]) == 5
    batches = [list(s) for s in streams]
    assert [len(b) for b in batches] == [5, 5]
    # Rank 1 reads only its shard: its samples are the 5 steps of that one episode.
    assert sorted(int(b.timestep[0]) for b in batches[1]) == [0, 1, 2, 3, 4]
    # Batches of 2 read by 2 loader workers: len() is what comes out, whole batches only.
    pairs = ShardStream(out, processor, rank=0, world_size=2, batch_size=2, shuffle_buffer=4)
    loader = torch.utils.data.DataLoader(pairs, batch_size=None, num_workers=2)
    assert len(loader) == 2
    assert [batch.actions.shape[0] for batch in loader] == [2, 2]
    with pytest.raises(ValueError, match="ranks"):
        ShardStream(out, processor, rank=0, world_size=4)

    recipe = get_recipe("demo-cpu").override(
        ["batch_size=2", "num_workers=0", "max_steps=2", "model.views=exterior_1"]
    )
    summary = train(recipe, out, tmp_path / "run", progress=False)
    assert summary["steps"] == 2 and (tmp_path / "run" / "model" / "config.json").exists()


def test_two_processes_train_on_their_own_shards(release, tmp_path):
    import os
    import subprocess

    from helpers import cli

    root, _ = release
    out = tmp_path / "shards"
    convert_droid(
        root / "raw", out, CONFIG, root / "calibration", episodes_per_shard=1, progress=False
    )
    args = ["train", "--recipe", "demo-cpu", "--data", str(out), "--out", str(tmp_path / "run")]
    args += ["--batch-size=2", "--num-workers=0", "--max-steps=3", "--model.views=exterior_1"]
    result = subprocess.run(
        cli(*args, torchrun=True),
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    metrics = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in metrics] == [1, 2, 3]


def test_depth_from_a_processed_release(release, tmp_path):
    """A depth file beside the recordings is used instead of stereo (uint16 mm here, as
    processed releases store it), and ``depth="array"`` skips an episode that lacks one."""
    root, folders = release
    raw = tmp_path / "raw"
    for name in ("with_depth", "without"):
        shutil.copytree(folders[1], raw / name)
    t = truth(folders[1])
    (raw / "with_depth" / "recordings" / "depth").mkdir()
    for serial in SERIALS:
        with h5py.File(raw / "with_depth" / "recordings" / "depth" / f"{serial}.h5", "w") as f:
            f["depth"] = np.round(t[f"{serial}_depth"] * 1000).astype(np.uint16)
    native = DroidConversion(preprocessing=Preprocessing(image_size=None), depth="array")
    report = convert_droid(raw, tmp_path / "out", native, root / "calibration", progress=False)
    rows = {r["source"].rsplit("/", 1)[-1]: r for r in report["rows"]}
    assert rows["without"]["status"] == "skipped" and "no depth file" in rows["without"]["reason"]
    store = EpisodeStore(tmp_path / "out" / "shard-00000")
    with store.open("with_depth") as reader:
        episode = reader.load()
    assert episode.metadata["calibration"]["wrist"]["depth"] == "depth file"
    steps = len(episode)
    for camera, serial in zip(("exterior_1", "exterior_2", "wrist"), SERIALS, strict=True):
        np.testing.assert_allclose(
            episode.cameras[camera]["depth"], t[f"{serial}_depth"][:steps], atol=1e-3
        )


def test_the_command_line(release, tmp_path, capsys):
    from fourdvla.cli import main

    root, _ = release
    out = tmp_path / "cli"
    args = ["data", "droid", str(root / "raw"), "--out", str(out), "--size", "140x84"]
    assert main([*args, "--calibration", str(root / "calibration"), "--limit", "2"]) == 0
    assert "written 2 episodes" in capsys.readouterr().out
    assert main(["data", "verify", str(out)]) == 0
    assert "all checksums match" in capsys.readouterr().out
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 2 and info["complete"] and info["incomplete_shards"] == 0
    with EpisodeStore(out / "shard-00000").open("SIM_success_2026-12-12_ep0") as reader:
        assert reader.image_size("wrist") == (84, 140)
