import json

import h5py
import numpy as np
import pytest
import torch
from helpers import make_episode, small_model

from fourdvla.data.dataset import EpisodeDataset, max_open_files
from fourdvla.data.episode import EpisodeError, EpisodeReader
from fourdvla.data.store import EpisodeStore
from fourdvla.geometry import backproject, crop_box, look_at
from fourdvla.normalize import ActionNormalizer
from fourdvla.observation import validate_observation
from fourdvla.policy import FourDVLAPolicy
from fourdvla.sampling import memory_bank_sample, thumbnail_phi, uniform_sample


@pytest.fixture
def store(tmp_path):
    store = EpisodeStore(tmp_path / "store", create=True)
    for i in range(3):
        store.write(f"ep{i}", make_episode(steps=8 + 2 * i, seed=i))
    return store


def test_round_trip(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    original = make_episode()
    store.write("one", original)
    with EpisodeStore(tmp_path).open("one") as reader:
        back = reader.load()
        phi = reader.phi("agentview")
    np.testing.assert_array_equal(back.actions, original.actions)
    np.testing.assert_array_equal(back.timestamps, original.timestamps)
    np.testing.assert_array_equal(back.proprio, original.proprio)
    assert back.instruction == original.instruction and back.metadata == original.metadata
    assert back.extras["note"] == b"hello"
    for name, cam in original.cameras.items():
        np.testing.assert_array_equal(back.cameras[name]["rgb"], cam["rgb"])  # lossless
        np.testing.assert_array_equal(back.cameras[name]["K"], cam["K"])
        np.testing.assert_array_equal(back.cameras[name]["cam_to_base"], cam["cam_to_base"])
        valid = cam["depth"] > 0
        np.testing.assert_array_equal(back.cameras[name]["depth"] > 0, valid)
        assert np.abs(back.cameras[name]["depth"] - cam["depth"])[valid].max() <= 0.0005 + 1e-6
    np.testing.assert_allclose(phi, thumbnail_phi(original.cameras["agentview"]["rgb"]))


def test_index_survives_crashes(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    store.write("a", make_episode(seed=1))
    store.write("b", make_episode(seed=2))
    # A crash between the rename and the index line, and a cut index line.
    (tmp_path / "index.jsonl").write_text(
        (tmp_path / "index.jsonl").read_text().splitlines()[0] + '\n{"name": "b", "ste'
    )
    # An interrupted write: the partial file is never an episode.
    (tmp_path / "episodes" / "c.h5.partial").write_bytes(b"half an episode")
    reopened = EpisodeStore(tmp_path)
    assert reopened.names() == ["a", "b"]
    assert EpisodeStore(tmp_path).names() == ["a", "b"]  # the repaired index is kept


def test_bad_files_and_episodes(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode())
    truncated = tmp_path / "episodes" / "truncated.h5"
    truncated.write_bytes(store.path("good").read_bytes()[:5000])
    foreign = tmp_path / "episodes" / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.zeros(3)
    assert EpisodeStore(tmp_path).names() == ["good"]  # both skipped
    with pytest.raises(EpisodeError, match=r"truncated\.h5"):
        EpisodeReader(truncated)
    with pytest.raises(EpisodeError, match=r"foreign\.h5: not a fourdvla episode"):
        EpisodeReader(foreign)

    bad = make_episode()
    bad.actions = bad.actions[:-1]
    with pytest.raises(EpisodeError, match="timestamps has 10 steps, actions 9"):
        store.write("bad", bad)
    bad = make_episode()
    bad.cameras["wrist"]["depth"] = bad.cameras["wrist"]["depth"][:, :-1]
    with pytest.raises(EpisodeError, match="cameras/wrist/depth: shape"):
        store.write("bad", bad)
    bad = make_episode()
    del bad.cameras["agentview"]["K"]
    with pytest.raises(EpisodeError, match=r"cameras/agentview/K: missing \(calibration\)"):
        store.write("bad", bad)
    bad = make_episode()
    bad.cameras["agentview"]["cam_to_base"] = bad.cameras["agentview"]["cam_to_base"] * 2
    with pytest.raises(EpisodeError, match="cam_to_base: not a rigid transform"):
        store.write("bad", bad)
    bad = make_episode()
    bad.cameras["agentview"]["cam_to_base"][3, :3, :3] *= 1.1  # one frame of ten
    with pytest.raises(EpisodeError, match="cam_to_base: not a rigid transform"):
        store.write("bad", bad)
    bad = make_episode()
    bad.cameras["wrist"]["K"][4, 0, 0] = np.nan
    with pytest.raises(EpisodeError, match="cameras/wrist/K: must be finite"):
        store.write("bad", bad)
    bad = make_episode()
    bad.cameras["wrist"]["cam_to_base"][:] = np.nan
    with pytest.raises(EpisodeError, match="cameras/wrist/cam_to_base: must be finite"):
        store.write("bad", bad)
    bad = make_episode()
    bad.proprio[2, 0] = np.inf
    with pytest.raises(EpisodeError, match="proprio must be finite"):
        store.write("bad", bad)
    bad = make_episode()
    bad.timestamps = np.zeros((10, 3))
    with pytest.raises(EpisodeError, match=r"timestamps must have shape \(T,\)"):
        store.write("bad", bad)
    bad = make_episode()
    bad.metadata["seed"] = np.int64(3)
    with pytest.raises(EpisodeError, match="metadata must be JSON-serialisable"):
        store.write("bad", bad)
    bad = make_episode()
    bad.metadata["action_rotation"] = "quaternion"
    with pytest.raises(EpisodeError, match="action_rotation 'quaternion' is not one of"):
        store.write("bad", bad)
    assert "bad" not in EpisodeStore(tmp_path)
    assert not list((tmp_path / "episodes").glob("*.partial"))
    with pytest.raises(ValueError, match="name"):
        store.write("../escape", make_episode())


def _tilted(angle: float) -> np.ndarray:
    """A camera pose whose rotation is off orthonormal by about ``angle``."""
    pose = look_at([1, 0, 1], [0, 0, 0])
    pose[:3, 0] += angle * pose[:3, 1]
    return pose


def _changed(matrix: np.ndarray, index: tuple[int, int], value: float) -> np.ndarray:
    out = matrix.copy()
    out[index] = value
    return out


K_GOOD = np.array([[30.0, 0, 32], [0, 30, 24], [0, 0, 1]])
# Variations around a good camera. Until the store and the observation contract shared one check,
# the store accepted the first three, which the contract then refused at serving time.
CALIBRATIONS = {
    "skewed row 1": (_changed(K_GOOD, (1, 0), 0.5), _tilted(0)),
    "last row not 0 0 1": (_changed(K_GOOD, (2, 1), 1e-3), _tilted(0)),
    "singular": (_changed(K_GOOD, (2, 2), 0.0), _tilted(0)),
    "good": (K_GOOD, _tilted(0)),
    "slightly off rigid": (K_GOOD, _tilted(5e-4)),
    "not rigid": (K_GOOD, _tilted(5e-3)),
    "negative fy": (_changed(K_GOOD, (1, 1), -30.0), _tilted(0)),
}


@pytest.mark.parametrize("case", sorted(CALIBRATIONS))
def test_the_store_and_the_observation_contract_accept_the_same_calibrations(tmp_path, case):
    K, pose = CALIBRATIONS[case]
    episode = make_episode(steps=3, views=("agentview",))
    episode.cameras["agentview"]["K"] = np.repeat(K[None], 3, axis=0)
    episode.cameras["agentview"]["cam_to_base"] = np.repeat(pose[None], 3, axis=0)
    try:
        EpisodeStore(tmp_path, create=True).write("one", episode)
        stored = True
    except EpisodeError as exc:
        stored = False
        assert "cameras/agentview/" in str(exc)
    camera = {key: episode.cameras["agentview"][key][1] for key in ("rgb", "depth", "K")}
    observation = {"instruction": "x", "cameras": {"agentview": {**camera, "cam_to_base": pose}}}
    try:
        validate_observation(observation)
        served = True
    except ValueError as exc:
        served = False
        assert "cameras['agentview']" in str(exc)
    assert stored == served
    assert stored == (case in ("good", "slightly off rigid"))


def test_info_and_statistics(store):
    info = store.info()
    assert info["episodes"] == 3 and info["steps"] == 8 + 10 + 12
    assert info["cameras"] == {"agentview": [(48, 64)], "wrist": [(48, 64)]}
    assert info["bytes"] > 0
    all_actions = np.concatenate([store.open(n).actions for n in store.names()])
    np.testing.assert_allclose(info["actions"]["q99"], np.quantile(all_actions, 0.99, axis=0))
    assert (store.root / "action_stats.json").exists()

    # The cache follows the episodes' contents, not just their number.
    store.write("ep0", make_episode(steps=8, seed=7))
    again = np.concatenate([store.open(n).actions for n in store.names()])
    np.testing.assert_allclose(store.action_statistics().q99, np.quantile(again, 0.99, axis=0))
    # Statistics of a subset are the subset's: a dataset's held-out episodes stay out.
    part = np.concatenate([store.open(n).actions for n in ("ep1", "ep2")])
    stats = store.action_statistics(["ep2", "ep1"])
    np.testing.assert_allclose(stats.q01, np.quantile(part, 0.01, axis=0))
    assert stats.count == len(part)


def test_dataset_samples(store):
    model = small_model(views=("agentview", "wrist"), window=5, num_frames=3, chunk=2)
    dataset = EpisodeDataset(store, model.processor)
    assert len(dataset) == 30 and dataset.skipped == []
    name, t = dataset.locate(8 + 7)
    assert (name, t) == ("ep1", 7)
    sample = dataset[8 + 7]
    assert len(sample.current) == 2 and sample.current[0].pixels.shape == (3, 112, 112)
    assert sample.history[0].pixels.shape == (3, 56, 56)
    # History offsets: memory bank sampling over the window of the stored frames' phi.
    with store.open("ep1") as reader:
        rgb = np.stack([reader.frame("agentview", i)["rgb"] for i in range(len(reader))])
        actions = reader.actions
    expected = memory_bank_sample(thumbnail_phi(rgb[7 - np.arange(5)]), 3)
    assert sample.history_offsets == expected[1:]
    # Normalised chunk targets, the last action repeated past the end.
    normalizer = ActionNormalizer("bounds_q99", store.action_statistics())
    np.testing.assert_allclose(sample.actions, normalizer.normalize(actions[[7, 8]]), atol=1e-6)
    last = dataset[8 + 9]
    np.testing.assert_allclose(last.actions, normalizer.normalize(actions[[9, 9]]), atol=1e-6)
    assert dataset[0].history == [] and dataset[1].history_offsets == [1]
    # DROID scaling is selectable.
    droid = EpisodeDataset(store, model.processor, normalization="droid_scale")
    np.testing.assert_allclose(droid[8 + 7].actions[0, :3], actions[7, :3] * 15, rtol=1e-5)


@pytest.mark.parametrize("sampler", ["mbs", "uniform"])
def test_dataset_and_policy_choose_the_same_history(tmp_path, sampler):
    store = EpisodeStore(tmp_path, create=True)
    store.write("long", make_episode(steps=14, views=("agentview",)))
    model = small_model(window=5, num_frames=3, sampler=sampler)
    dataset = EpisodeDataset(store, model.processor)
    policy = FourDVLAPolicy(model)
    with store.open("long") as reader:
        for t in range(len(reader)):
            observation = {
                "instruction": reader.instruction,
                "cameras": {"agentview": reader.frame("agentview", t)},
            }
            policy.prepare(observation)  # the offsets are chosen here; no forward pass needed
            assert dataset[t].history_offsets == policy.last_offsets[1:], t
            assert policy.last_offsets[0] == 0
    # The window slid over frames that differ: memory bank sampling is not uniform here.
    if sampler == "mbs":
        chosen = [dataset.history_offsets("long", t) for t in range(5, 14)]
        assert any(offsets != uniform_sample(5, 3) for offsets in chosen)


def test_random_crop_keeps_the_geometry(store):
    model = small_model(num_frames=1, crop_area=0.81)
    dataset = EpisodeDataset(store, model.processor, augment=True)
    plain = EpisodeDataset(store, model.processor, augment=False)
    a, b = dataset[3].current[0], plain[3].current[0]
    assert not torch.equal(a.pixels, b.pixels)  # a random box, not the centre one
    # Without augmentation the sample is what the policy sees at inference: the centre box
    # (90% of each side here), K shifted by it.
    name, t = plain.locate(3)
    frame = store.open(name).frame("agentview", t)
    inference = model.processor.view(frame, model.config.current_size)
    assert torch.equal(b.pixels, inference.pixels) and torch.equal(b.points, inference.points)
    H, W = frame["rgb"].shape[:2]
    top, left, h, w = crop_box(H, W, 0.81)
    assert (h, w) == (round(0.9 * H), round(0.9 * W))
    assert (top, left) == ((H - h) // 2, (W - w) // 2)
    whole = small_model(num_frames=1).processor.view(frame, model.config.current_size)
    assert not torch.equal(whole.pixels, inference.pixels)
    assert torch.equal(dataset[3].current[0].pixels, a.pixels)  # deterministic per epoch
    dataset.set_epoch(1)
    assert not torch.equal(dataset[3].current[0].pixels, a.pixels)
    # The synthetic table is the plane z = 0: cropped points stay on it.
    for view in (a, b):
        z = view.points[..., 2][view.point_mask]
        assert (z.abs() < 0.005).float().mean() > 0.5


def test_dataloader_workers_agree_and_feed_the_model(store):
    model = small_model(views=("agentview", "wrist"), window=5, num_frames=3)
    dataset = EpisodeDataset(store, model.processor)

    def batches(workers):
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=4, num_workers=workers, collate_fn=dataset.collate
        )
        return list(loader)

    serial, parallel = batches(0), batches(2)
    assert len(serial) == len(parallel) == 8
    for x, y in zip(serial, parallel, strict=True):
        assert torch.equal(x.current_pixels, y.current_pixels)
        assert torch.equal(x.history_offsets, y.history_offsets)
    out = model(serial[3])
    assert torch.isfinite(out.loss)


def test_dataset_keeps_at_most_open_files_readers_and_reads_the_same(store):
    model = small_model(views=("agentview", "wrist"), window=5, num_frames=3)
    full = EpisodeDataset(store, model.processor, augment=True)
    one = EpisodeDataset(store, model.processor, augment=True, open_files=1)
    order = [0, 20, 9, 1, 21, 10, 2]  # ep0, ep2, ep1, ... : every read past the first reopens
    for index in order:
        x, y = full[index], one[index]
        assert torch.equal(x.current[0].pixels, y.current[0].pixels)
        assert torch.equal(x.current[0].points, y.current[0].points)
        assert x.history_offsets == y.history_offsets
        assert len(one._readers) == 1
    assert len(full._readers) == 3
    assert 16 <= max_open_files() <= 1024


def test_dataset_skips_bad_episodes(store):
    store.path("ep2").write_bytes(store.path("ep2").read_bytes()[:4000])
    model = small_model(views=("agentview", "wrist"))
    dataset = EpisodeDataset(store, model.processor)
    assert dataset.episodes == ["ep0", "ep1"] and dataset.skipped[0][0] == "ep2"
    assert "ep2.h5" in dataset.skipped[0][1]
    wrist_only = small_model(views=("front",))
    assert EpisodeDataset(store, wrist_only.processor).skipped[0][1] == "no camera ['front']"


def test_backprojection_of_stored_frames_lands_on_the_table(store):
    with store.open("ep0") as reader:
        frame = reader.frame("agentview", 0)
    points = backproject(frame["depth"], frame["K"], frame["cam_to_base"])
    z = points[..., 2][np.isfinite(points[..., 2])]
    assert np.mean(np.abs(z) < 0.001) > 0.5  # mm depth keeps the table within a millimetre


def test_data_info_command(store, capsys):
    from fourdvla.cli import main

    assert main(["data", "info", str(store.root)]) == 0
    printed = capsys.readouterr().out
    assert "3 episodes, 30 steps" in printed and "camera agentview: 48x64" in printed
    assert main(["data", "info", str(store.root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 3
    assert main(["data", "info", str(store.root / "episodes")]) == 2
    assert "not an episode store" in capsys.readouterr().err
