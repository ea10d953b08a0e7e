"""LIBERO demo files -> episode store, on files this test makes in LIBERO's layout (the original
files cannot be downloaded here)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the sim extra")
h5py = pytest.importorskip("h5py")

from libero_demos import short_demo, write_libero_file

from fourdvla.data.libero import convert, noop_mask
from fourdvla.data.store import EpisodeStore
from fourdvla.sim import LiberoEnv
from fourdvla.sim.cameras import LIBERO_TABLETOP_RIG


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("libero") / "pick_up_the_black_bowl_demo.hdf5"
    write_libero_file(path, "libero_spatial", 0, [(3, short_demo(0)), (5, short_demo(1))])
    return path


def test_noop_mask():
    actions = np.zeros((5, 7))
    actions[:, 6] = [-1, -1, 1, 1, 1]
    actions[3, 0] = 0.2
    assert noop_mask(actions).tolist() == [True, True, False, False, True]


def test_converted_frames_match_a_fresh_render(demo_file, tmp_path):
    report = convert(
        [demo_file],
        tmp_path,
        cameras=("agentview",),
        rig=(45,),
        height=64,
        width=64,
        keep_failed=True,
        progress=False,
    )
    assert report["written"] == 2 and report["dropped"] == 0 and report["noops_removed"] == 6
    store = EpisodeStore(tmp_path)
    name = "pick_up_the_black_bowl_demo_demo_1"
    with h5py.File(demo_file) as f:
        states, actions = f["data/demo_1/states"][:], f["data/demo_1/actions"][:]
        xml = f["data/demo_1"].attrs["model_file"]
    with store.open(name) as episode:
        assert len(episode) == 7 and episode.cameras == ["agentview", "mv_045"]
        np.testing.assert_allclose(episode.actions[:, :6], actions[3:, :6], atol=1e-6)
        assert (episode.actions[:, 6] == 0).all()  # LIBERO's -1 (open) is 0
        np.testing.assert_allclose(episode.timestamps, np.arange(3, 10) / 20)
        frames = [episode.frame(cam, 4) for cam in episode.cameras]
    env = LiberoEnv(
        "libero_spatial",
        0,
        cameras=("agentview", "mv_045"),
        extra_cameras=LIBERO_TABLETOP_RIG.cameras([45]),
        height=64,
        width=64,
        hard_reset=False,
    )
    env.load_model_xml(xml)
    env.set_state(states[3 + 4])
    for cam, frame in zip(("agentview", "mv_045"), frames, strict=True):
        fresh = env.camera(cam)
        np.testing.assert_array_equal(fresh["rgb"], frame["rgb"])
        np.testing.assert_allclose(fresh["depth"], frame["depth"], atol=5e-4 + 1e-6)
        np.testing.assert_allclose(fresh["cam_to_base"], frame["cam_to_base"], atol=1e-9)
        np.testing.assert_allclose(fresh["K"], frame["K"])
    env.close()


def test_failed_replays_and_bad_files_are_dropped_with_reasons(demo_file, tmp_path):
    foreign = tmp_path / "foreign.hdf5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.zeros(2)
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(demo_file.read_bytes()[:3000])
    broken = tmp_path / "broken.hdf5"
    with h5py.File(demo_file) as src, h5py.File(broken, "w") as dst:
        src.copy("data", dst)
        del dst["data/demo_0/states"]
        dst["data/demo_0/states"] = src["data/demo_0/states"][:-2]
    report = convert(
        [demo_file, foreign, truncated, broken],
        tmp_path / "store",
        cameras=("agentview",),
        height=32,
        width=32,
        progress=False,
    )
    assert report["written"] == 0
    reasons = report["drop_reasons"]
    assert reasons["replay fails the task"] == 3  # random short demos never solve the task
    assert any("foreign.hdf5" in r and "not a LIBERO demo file" in r for r in reasons)
    assert any("truncated.hdf5: not a readable HDF5 file" in r for r in reasons)
    assert any(
        "broken.hdf5: data/demo_0: actions (10, 7) and states (8, 92) differ" in r for r in reasons
    )


def test_a_killed_conversion_resumes_to_the_same_store(tmp_path):
    source = tmp_path / "pick_up_the_black_bowl_demo.hdf5"
    write_libero_file(source, "libero_spatial", 1, [(i, short_demo(i, steps=12)) for i in range(3)])
    command = [
        sys.executable,
        "-m",
        "fourdvla.cli",
        "data",
        "libero-render",
        str(source),
        "--cameras",
        "agentview",
        "--height",
        "48",
        "--width",
        "48",
        "--keep-failed",
    ]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [*command, "--out", str(killed)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    index = killed / "index.jsonl"
    deadline = time.time() + 300
    while not (index.exists() and index.read_text().count("\n") >= 1):
        assert time.time() < deadline and proc.poll() is None, "conversion never wrote"
        time.sleep(0.05)
    time.sleep(0.3)  # into the next episode
    os.killpg(proc.pid, signal.SIGKILL)  # the worker too
    proc.wait()
    assert 1 <= len(EpisodeStore(killed)) < 3
    subprocess.run([*command, "--out", str(killed)], check=True, capture_output=True)
    whole = tmp_path / "whole"
    subprocess.run([*command, "--out", str(whole)], check=True, capture_output=True)
    a, b = EpisodeStore(killed), EpisodeStore(whole)
    assert a.names() == b.names() and len(a) == 3
    for name in a.names():
        x, y = a.open(name).load(), b.open(name).load()
        np.testing.assert_array_equal(x.actions, y.actions)
        for cam in x.cameras:
            for key in ("rgb", "depth", "K", "cam_to_base"):
                np.testing.assert_array_equal(x.cameras[cam][key], y.cameras[cam][key])
