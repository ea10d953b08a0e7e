"""The training data of the spatial experiments: a pool of cameras feeding the primary view, and
coordinate-system chaos per (episode, camera) source."""

import numpy as np
import pytest
import torch
from helpers import make_episode
from scipy.spatial.transform import Rotation

from fourdvla.data.chaos import FrameChaos
from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.geometry import change_robot_frame
from fourdvla.model import FourDVLA
from fourdvla.normalize import ActionStatistics

SMALL = {"current_size": (56, 56), "history_size": (28, 28), "window": 4, "num_frames": 2}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    store = EpisodeStore(tmp_path_factory.mktemp("chaos") / "store", create=True)
    for i in range(2):
        episode = make_episode(steps=6 + i, seed=i, views=("agentview", "wrist"))
        episode.metadata["action_rotation"] = "rotvec"
        store.write(f"ep{i}", episode)
    bare = make_episode(steps=5, seed=7, views=("agentview", "wrist"))  # no action_rotation
    store.write("bare", bare)
    return store


def processor(views):
    return FourDVLA.from_preset("tiny", views=views, chunk=2, **SMALL).processor


def test_frames_are_reproducible_per_pair_and_within_their_ranges():
    chaos = FrameChaos(rotation_deg=30, translation_m=0.5, seed=3)
    q, t = chaos.frame("ep0", "mv_060")
    q2, t2 = FrameChaos(rotation_deg=30, translation_m=0.5, seed=3).frame("ep0", "mv_060")
    np.testing.assert_array_equal(t, t2)
    assert (q * q2.inv()).magnitude() == 0
    draws = [chaos.frame(f"ep{i}", c) for i in range(40) for c in ("mv_000", "mv_060")]
    angles = np.array([q.as_rotvec() for q, _ in draws])
    assert np.allclose(angles[:, :2], 0)  # about the base z axis only
    assert np.abs(np.degrees(angles[:, 2])).max() <= 30
    assert np.abs(np.degrees(angles[:, 2])).max() > 20  # uniform over the range, not fixed
    assert np.abs([t for _, t in draws]).max() <= 0.5
    assert len({tuple(t) for _, t in draws}) == len(draws)  # every pair its own frame
    other = FrameChaos(rotation_deg=30, translation_m=0.5, seed=4).frame("ep0", "mv_060")[1]
    assert not np.allclose(other, t)
    assert FrameChaos(translation_m=0.5).frame("ep0", "a")[0].magnitude() == 0  # level 0
    with pytest.raises(ValueError, match="rotation_deg"):
        FrameChaos(rotation_deg=-1)
    with pytest.raises(ValueError, match="translation_m"):
        FrameChaos(translation_m=-0.1)


def test_a_view_pool_makes_every_pool_camera_a_source_of_the_primary_view(store):
    pooled = EpisodeDataset(
        store, processor(("primary",)), view_pool=("agentview", "wrist"), episodes=["ep0", "ep1"]
    )
    assert pooled.sources == [
        ("ep0", "agentview"),
        ("ep0", "wrist"),
        ("ep1", "agentview"),
        ("ep1", "wrist"),
    ]
    assert len(pooled) == 2 * 6 + 2 * 7
    assert list(pooled.episode_indices(1)) == list(range(12, 26))
    wrist = EpisodeDataset(store, processor(("wrist",)), episodes=["ep0", "ep1"])
    name, camera, t = pooled.locate_source(6 + 4)  # ep0 seen from the wrist, step 4
    assert (name, camera, t) == ("ep0", "wrist", 4)
    sample, expected = pooled[10], wrist[4]
    for got, want in zip(
        sample.current + sample.history, expected.current + expected.history, strict=True
    ):
        torch.testing.assert_close(got.pixels, want.pixels)
        torch.testing.assert_close(got.points, want.points)
    assert sample.history_offsets == expected.history_offsets
    torch.testing.assert_close(sample.actions, expected.actions)
    with pytest.raises(ValueError, match="overlaps"):
        EpisodeDataset(store, processor(("primary", "wrist")), view_pool=("agentview", "wrist"))
    missing = EpisodeDataset(store, processor(("primary",)), view_pool=("mv_000", "mv_060"))
    assert {reason for _, reason in missing.skipped} == {"no camera [('mv_000', 'mv_060')]"}


def test_chaos_moves_labels_and_camera_poses_but_not_images(store):
    chaos = FrameChaos(rotation_deg=90, translation_m=0.5, seed=1)
    proc = processor(("primary", "wrist"))
    plain = EpisodeDataset(store, proc, view_pool=("agentview",), episodes=["ep0", "ep1"])
    moved = EpisodeDataset(store, proc, view_pool=("agentview",), chaos=chaos)
    assert moved.skipped == [("bare", moved.skipped[0][1])]
    assert "action_rotation" in moved.skipped[0][1]
    assert len(moved) == len(plain) == 13
    q, t = chaos.frame("ep1", "agentview")
    raw = store.open("ep1").actions
    labels = moved.actions("ep1", "agentview")
    np.testing.assert_allclose(labels[:, :3], raw[:, :3] @ q.as_matrix().T, atol=1e-6)
    np.testing.assert_allclose(labels[:, 3:6], raw[:, 3:6] @ q.as_matrix().T, atol=1e-6)
    np.testing.assert_array_equal(labels[:, 6], raw[:, 6])
    # The bounds are those of the labels trained on.
    both = np.concatenate([moved.actions("ep0", "agentview"), labels])
    assert moved.normalizer.stats == ActionStatistics.from_actions(both)
    a, b = moved[6 + 3], plain[6 + 3]  # ep1, step 3
    for got, want in zip(a.current + a.history, b.current + b.history, strict=True):
        torch.testing.assert_close(got.pixels, want.pixels)  # the images are untouched
        mask = want.point_mask
        assert torch.equal(got.point_mask, mask)
        # Every camera of the sample, the wrist too, is in the source's frame.
        expected = want.points[mask].double().numpy() @ q.as_matrix().T + t
        np.testing.assert_allclose(got.points[mask].numpy(), expected, atol=1e-4)
    expected = moved.normalizer.normalize(labels[[3, 4]])
    np.testing.assert_allclose(a.actions.numpy(), expected, atol=1e-6)


def test_chaos_uses_the_episodes_rotation_parametrisation(tmp_path):
    store = EpisodeStore(tmp_path / "store", create=True)
    episode = make_episode(steps=4, seed=2, views=("agentview",))
    episode.actions[:, 3:6] = [0.6, -0.4, 0.3]
    episode.metadata["action_rotation"] = "euler_xyz"
    store.write("ep", episode)
    chaos = FrameChaos(rotation_deg=90, seed=5)
    dataset = EpisodeDataset(store, processor(("agentview",)), chaos=chaos)
    q, t = chaos.frame("ep", "agentview")
    want = change_robot_frame(q, t, action=episode.actions, action_rotation="euler_xyz").action
    np.testing.assert_allclose(dataset.actions("ep", "agentview"), want, atol=1e-6)
    rotvec = change_robot_frame(q, t, action=episode.actions, action_rotation="rotvec").action
    assert not np.allclose(want[:, 3:6], rotvec[:, 3:6], atol=1e-3)
    assert Rotation.from_euler("xyz", want[0, 3:6]).magnitude() == pytest.approx(
        Rotation.from_euler("xyz", [0.6, -0.4, 0.3]).magnitude()
    )
