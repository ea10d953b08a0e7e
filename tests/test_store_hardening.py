"""The store reads episode files and index lines from elsewhere as untrusted input: a file may
declare far more than it holds, point outside itself, or name paths out of the store, and a
reader never follows, allocates for or writes because of any of it."""

import json
import os
import re
import subprocess
import sys

import h5py
import numpy as np
import pytest
from helpers import make_episode, small_model

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.droid import read_raw_episode
from fourdvla.data.droid_recordings import DroidError, depth_array, stereo_frames
from fourdvla.data.episode import EpisodeError, EpisodeReader
from fourdvla.data.store import EpisodeStore

STEPS = 40_000_000  # a 10 KB file declaring 40 M steps


def _declare_huge(path, layout: str) -> None:
    """An episode file that declares STEPS steps it never stores: chunked datasets without a
    written chunk, or contiguous ones never written (both read back as fill values)."""
    chunked = layout == "chunked"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "fourdvla.episode/1"
        f.attrs["instruction"] = "pick"
        f.attrs["metadata"] = "{}"
        shapes = {
            "actions": ((STEPS, 7), "f4"),
            "timestamps": ((STEPS,), "f8"),
            "cameras/agentview/rgb": ((STEPS, 48, 64, 3), "u1"),
            "cameras/agentview/depth": ((STEPS, 48, 64), "u2"),
            "cameras/agentview/K": ((STEPS, 3, 3), "f8"),
            "cameras/agentview/cam_to_base": ((STEPS, 4, 4), "f8"),
            "cameras/agentview/phi": ((STEPS, 768), "f4"),
        }
        for key, (shape, dtype) in shapes.items():
            chunks = (65536, *shape[1:]) if chunked else None
            if key.endswith(("rgb", "depth")):  # chunked as written: one frame per chunk
                chunks = (1, *shape[1:])
            f.create_dataset(key, shape=shape, dtype=dtype, chunks=chunks)


@pytest.mark.parametrize("layout", ["chunked", "contiguous"])
def test_a_file_declaring_steps_it_does_not_store_is_refused_unread(tmp_path, layout):
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode())
    huge = tmp_path / "episodes" / "huge.h5"
    _declare_huge(huge, layout)
    assert huge.stat().st_size < 20_000
    with pytest.raises(EpisodeError, match=r"huge\.h5: refused: .*actions: declares"):
        EpisodeReader(huge)
    # Opened in a fresh process: the peak memory stays far below the 1.1 GB of its actions.
    script = (
        "import resource, sys\n"
        "from fourdvla.data.store import EpisodeStore\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "names = EpisodeStore(sys.argv[1]).names()\n"
        "grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before\n"
        "print(names, grown // 1024)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out[0] == "['good']" and int(out[1]) < 200, out  # MiB


def _with_honest_extras(store, name) -> dict:
    """Write episode ``name`` with extras of every layout that holds its own data:
    variable-length strings (stored as heap references), compressed chunks, empty and scalar
    datasets. Returns the extras."""
    episode = make_episode()
    episode.extras = {
        "text": "a scene description " * 50,
        "names": np.array(["ab", "cde"], dtype=h5py.string_dtype()),
        "states": np.arange(600.0).reshape(10, 60),
        "empty": np.zeros((0, 3)),
        "scalar": np.float64(2.5),
        "none": h5py.Empty("f4"),
    }
    store.write(name, episode)
    with h5py.File(store.path(name), "a") as f:
        f.create_dataset(
            "extras/packed", data=np.ones((40, 50)), chunks=(7, 50), compression="gzip"
        )
    return episode.extras | {"packed": np.ones((40, 50))}


def test_an_attribute_that_is_an_array_is_never_read(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode())
    odd = tmp_path / "episodes" / "odd.h5"
    odd.write_bytes(store.path("good").read_bytes())
    with h5py.File(odd, "a") as f:
        f.attrs["format"] = np.array(["fourdvla.episode/1"] * 3, dtype=h5py.string_dtype())
    with pytest.raises(EpisodeError, match=r"odd\.h5: not a fourdvla episode"):
        EpisodeReader(odd)
    assert EpisodeStore(tmp_path).names() == ["good"]


def _point_outside(path, kind: str, secret) -> None:
    """Add ``extras/secret`` to an episode file, its data elsewhere."""
    with h5py.File(path, "a") as f:
        if kind == "external storage":
            size = os.path.getsize(secret)
            f.create_dataset(
                "extras/secret", shape=(size,), dtype="u1", external=[(secret, 0, size)]
            )
        elif kind == "external link":
            with h5py.File(secret.with_suffix(".h5"), "w") as other:
                other["data"] = np.frombuffer(secret.read_bytes(), np.uint8)
            f["extras/secret"] = h5py.ExternalLink(str(secret.with_suffix(".h5")), "/data")
        elif kind == "soft link":
            f["extras/secret"] = h5py.SoftLink("/actions")
        else:  # a virtual dataset mapping another file's data
            with h5py.File(secret.with_suffix(".h5"), "w") as other:
                other["data"] = np.frombuffer(secret.read_bytes(), np.uint8)
            source = h5py.VirtualSource(str(secret.with_suffix(".h5")), "data", shape=(6,))
            layout = h5py.VirtualLayout(shape=(6,), dtype="u1")
            layout[:] = source
            f.create_virtual_dataset("extras/secret", layout)


@pytest.mark.parametrize("kind", ["external storage", "external link", "soft link", "virtual"])
def test_a_file_pointing_outside_itself_is_refused(tmp_path, kind):
    secret = tmp_path / "secret.txt"
    secret.write_bytes(b"hunter")  # stands for /etc/shadow or a key file
    store = EpisodeStore(tmp_path / "store", create=True)
    extras = _with_honest_extras(store, "good")
    store.write("bad", make_episode(seed=1))
    with h5py.File(store.path("bad"), "r") as f:  # the file itself is an episode like any other
        assert f.attrs["format"] == "fourdvla.episode/1"
    _point_outside(store.path("bad"), kind, secret)
    refused = {"external storage": "external raw storage", "virtual": "a virtual dataset"}
    match = rf"bad\.h5: refused: extras/secret: .*{refused.get(kind, kind)}"
    with pytest.raises(EpisodeError, match=match):
        EpisodeStore(tmp_path / "store").open("bad")  # listed, but never read
    with EpisodeStore(tmp_path / "store").open("good") as reader:  # no honest file refused
        assert reader.extra("text").decode() == extras["text"]
        assert [n.decode() for n in reader.extra("names")] == ["ab", "cde"]
        assert reader.extra("empty").shape == (0, 3) and reader.extra("scalar") == 2.5
        assert reader.extra("none") == h5py.Empty("f4")
        for key in ("states", "packed"):
            np.testing.assert_array_equal(reader.extra(key), extras[key])


@pytest.mark.parametrize(
    "line",
    [
        {"steps": 10, "instruction": "x", "cameras": {}, "bytes": 1},  # no name
        [1, 2, 3],
        "a string",
        {"name": 5, "steps": 10, "instruction": "x", "cameras": {}, "bytes": 1},
        {"name": "good", "steps": "10", "instruction": "x", "cameras": {}, "bytes": 1},
        {"name": "good", "steps": 10, "instruction": "x", "cameras": {"a": [48]}, "bytes": 1},
        {"name": "good", "steps": -1, "instruction": "x", "cameras": {}, "bytes": 1},
        "nested",
    ],
)
def test_a_malformed_index_line_raises_episode_error(tmp_path, line):
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode())
    with open(tmp_path / "index.jsonl", "a") as f:
        f.write(("[" * 100_000 + "]" * 100_000 if line == "nested" else json.dumps(line)) + "\n")
    with pytest.raises(EpisodeError, match=r"index\.jsonl:2: "):
        EpisodeStore(tmp_path)


@pytest.mark.parametrize("name", ["../../outside", "../episodes/../../outside", "/abs/outside"])
def test_an_index_name_never_reaches_outside_the_store(tmp_path, name):
    store = EpisodeStore(tmp_path / "store", create=True)
    store.write("good", make_episode())
    # A real episode outside the store, where the name would lead.
    outside = EpisodeStore(tmp_path / "elsewhere", create=True)
    outside.write("outside", make_episode(seed=3))
    (tmp_path / "outside.h5").write_bytes(outside.path("outside").read_bytes())
    if name.startswith("/"):
        name = str(tmp_path / "outside")
    entry = {"name": name, "steps": 10, "instruction": "x", "cameras": {}, "bytes": 1}
    with open(tmp_path / "store" / "index.jsonl", "a") as f:
        f.write(json.dumps(entry) + "\n")
    with pytest.raises(EpisodeError, match="not a valid episode name"):
        EpisodeStore(tmp_path / "store")
    for bad in (name, "..", ".hidden", "a\0b", ""):
        with pytest.raises(EpisodeError, match="not a valid episode name"):
            store.path(bad)
        with pytest.raises(ValueError, match="not a valid episode name"):
            store.write(bad, make_episode())


def test_opening_a_store_never_writes_to_it(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    store.write("a", make_episode(seed=1))
    store.write("b", make_episode(seed=2))
    index = tmp_path / "index.jsonl"
    index.write_text(index.read_text().splitlines()[0] + "\n")  # a crash before b's line
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.rglob("*") if p.is_file()}
    for _ in range(2):
        assert EpisodeStore(tmp_path).names() == ["a", "b"]  # b read back from its file
    after = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before
    # A writer lists what the crash left out, once.
    writer = EpisodeStore(tmp_path)
    writer.write("c", make_episode(seed=3))
    names = [json.loads(line)["name"] for line in index.read_text().splitlines()]
    assert names == ["a", "b", "c"]
    assert EpisodeStore(tmp_path).index["b"] == store.index["b"]


def _raw_droid_episode(folder, serial: str) -> None:
    """A raw DROID episode folder with metadata and a trajectory, one camera serial hostile."""
    folder.mkdir(parents=True)
    metadata = {
        "uuid": "lab+1+2026",
        "current_task": "put the cup away",
        "ext1_cam_serial": serial,
        "ext2_cam_serial": "21000002",
        "wrist_cam_serial": "13000003",
    }
    (folder / "metadata_lab+1+2026.json").write_text(json.dumps(metadata))
    with h5py.File(folder / "trajectory.h5", "w") as f:
        f["observation/robot_state/cartesian_position"] = np.zeros((4, 6))
        f["observation/robot_state/gripper_position"] = np.zeros(4)
        f["observation/camera_extrinsics/21000002_left"] = np.zeros((4, 6))


@pytest.mark.parametrize("serial", ["../../../planted", "/tmp/planted", "21000001/../../x", ""])
def test_a_droid_serial_never_forms_a_path_outside_the_episode(tmp_path, serial):
    episode = tmp_path / "raw" / "episode"
    _raw_droid_episode(episode, serial)
    with pytest.raises(DroidError, match="is not a plain serial"):
        read_raw_episode(episode)
    # Where ../../../planted leads from recordings/depth/: a depth file outside the episode.
    with h5py.File(tmp_path / "raw" / "planted.h5", "w") as f:
        f["depth"] = np.ones((4, 2, 2), np.float32)
    for read in (
        lambda: depth_array(episode, serial, np.arange(4), 4, (2, 2)),
        lambda: stereo_frames(episode, serial, np.arange(4), 4),
    ):
        with pytest.raises(DroidError, match="is not a plain serial"):
            read()
    _raw_droid_episode(tmp_path / "plain", "21000001")
    assert read_raw_episode(tmp_path / "plain").serials["exterior_1"] == "21000001"


def _replace(path, key: str, data) -> None:
    """Put ``data`` in place of dataset ``key`` of an episode file (gzip for large arrays)."""
    with h5py.File(path, "a") as f:
        del f[key]
        big = np.asarray(data).nbytes > 1 << 20
        f.create_dataset(key, data=data, compression="gzip" if big else None)


def _set(path, key: str, change) -> None:
    with h5py.File(path, "a") as f:
        values = f[key][:]
        change(values)
        f[key][...] = values


def _nan_pose(values):
    values[2, 0, 3] = np.nan


def _zero_K(values):
    values[:] = 0.0


DAMAGE = {
    "string actions": (
        lambda p: _replace(p, "actions", np.full((6, 7), b"0.1", dtype="S3")),
        r"actions: dtype \|S3, not floating point",
    ),
    "compound actions": (
        lambda p: _replace(p, "actions", np.zeros((6, 7), dtype=[("a", "f4"), ("b", "f4")])),
        r"actions: dtype .*, not floating point",
    ),
    "NaN cam_to_base": (
        lambda p: _set(p, "cameras/agentview/cam_to_base", _nan_pose),
        r"cameras/agentview/cam_to_base: must be finite",
    ),
    "all-zero K": (
        lambda p: _set(p, "cameras/agentview/K", _zero_K),
        r"cameras/agentview/K: not a pinhole",
    ),
    "oversized phi": (  # about 0.6 MB on disk, 4.8 GB in memory
        lambda p: _replace(p, "cameras/agentview/phi", np.zeros((6, 200_000), np.float32)),
        r"cameras/agentview/phi: shape \(6, 200000\), not rows of \(768,\)",
    ),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_episode_is_skipped_with_its_reason(tmp_path, damage):
    """Each passed the open-time check and failed mid-training (or gave NaN points)."""
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode(steps=6, views=("agentview",)))
    store.write("bad", make_episode(steps=6, seed=1, views=("agentview",)))
    change, reason = DAMAGE[damage]
    change(store.path("bad"))
    with pytest.raises(EpisodeError, match=reason):
        EpisodeStore(tmp_path).open("bad")
    info = EpisodeStore(tmp_path).info()
    assert info["episodes"] == 1 and info["steps"] == 6
    assert re.search(reason, info["skipped"]["bad"])
    model = small_model(views=("agentview",), window=5, num_frames=3)
    dataset = EpisodeDataset(EpisodeStore(tmp_path), model.processor)
    assert dataset.episodes == ["good"] and len(dataset) == 6
    assert [name for name, _ in dataset.skipped] == ["bad"]
    assert np.isfinite(dataset[5].current[0].points).all()  # the rest is usable


def test_an_index_entry_is_checked_against_its_file(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode(steps=6, views=("agentview",)))
    store.write("liar", make_episode(steps=6, seed=1, views=("agentview",)))
    index = tmp_path / "index.jsonl"
    entries = [json.loads(line) for line in index.read_text().splitlines()]
    entries[1]["steps"] = 10**12  # a 6-step file
    index.write_text("".join(json.dumps(e) + "\n" for e in entries))
    store = EpisodeStore(tmp_path)
    with pytest.raises(EpisodeError, match=r"index says 1000000000000 steps .* holds 6"):
        store.open("liar")
    info = store.info()
    assert (info["episodes"], info["steps"]) == (1, 6) and "liar" in info["skipped"]
    model = small_model(views=("agentview",), window=5, num_frames=3)
    dataset = EpisodeDataset(store, model.processor)
    assert len(dataset) == 6 and [name for name, _ in dataset.skipped] == ["liar"]


def test_a_name_too_long_for_a_file_is_refused_not_an_os_error(tmp_path):
    store = EpisodeStore(tmp_path, create=True)
    store.write("good", make_episode())
    long = "x" * 300
    with pytest.raises(ValueError, match="not a valid episode name"):
        store.write(long, make_episode())
    entry = {"name": long, "steps": 10, "instruction": "x", "cameras": {}, "bytes": 1}
    with open(tmp_path / "index.jsonl", "a") as f:
        f.write(json.dumps(entry) + "\n")
    with pytest.raises(EpisodeError, match=r"index\.jsonl:2: 'x+' is not a valid episode name"):
        EpisodeStore(tmp_path)
