"""Sharded conversion without the simulator: interruption, resume, checksums."""

import numpy as np
import pytest
from helpers import make_episode

from fourdvla.data.shards import plan_shards, read_manifest, run_sharded, verify


class Converter:
    """Makes a small episode per source; raises KeyboardInterrupt at ``interrupt_at``."""

    def __init__(self, interrupt_at=None):
        self.interrupt_at, self.calls = interrupt_at, []

    def name(self, source):
        return source

    def __call__(self, source):
        if source == self.interrupt_at:
            raise KeyboardInterrupt
        if source == "bad":
            raise ValueError("a reason")
        self.calls.append(source)
        return make_episode(steps=4, seed=len(self.calls), views=("agentview",)), {}


def test_an_interrupted_conversion_keeps_its_manifest_and_resumes(tmp_path):
    plans = plan_shards(["a", "b", "bad", "c", "d"], per_shard=2)
    assert [p.sources for p in plans] == [("a", "b"), ("bad", "c"), ("d",)]
    with pytest.raises(KeyboardInterrupt):
        run_sharded(plans, tmp_path, Converter(interrupt_at="c"), {"v": 1}, progress=False)
    manifest = read_manifest(tmp_path)
    assert [s["complete"] for s in manifest["shards"]] == [True, False, False]
    assert manifest["episodes"] == 2 and not manifest["complete"]

    again = Converter()
    report = run_sharded(plans, tmp_path, again, {"v": 1}, progress=False)
    assert again.calls == ["c", "d"]  # shard 0 was complete; nothing is converted twice
    assert report["written"] == 2 and report["present"] == 2 and report["skipped"] == 1
    assert report["reasons"] == {"a reason": 1} and report["complete"]
    assert read_manifest(tmp_path)["episodes"] == 4 and verify(tmp_path) == []

    path = tmp_path / "shard-00001" / "episodes" / "c.h5"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert verify(tmp_path) == [f"{path}: checksum mismatch"]
    with pytest.raises(ValueError, match="other settings"):
        run_sharded(plans, tmp_path, Converter(), {"v": 2}, progress=False)


def test_new_sources_rebuild_their_shards_and_the_stream_reads_the_manifest(tmp_path):
    from helpers import small_model

    from fourdvla.data.shards import ShardStream

    run_sharded(plan_shards(["b", "c"], per_shard=2), tmp_path, Converter(), {}, progress=False)
    # A new source sorted first moves "c" into the next shard: shard 0 is rebuilt, not appended to.
    plans = plan_shards(["a", "b", "c"], per_shard=2)
    run_sharded(plans, tmp_path, Converter(), {}, progress=False)
    names = {
        s["name"]: [e["name"] for e in s["episodes"]] for s in read_manifest(tmp_path)["shards"]
    }
    assert names == {"shard-00000": ["a", "b"], "shard-00001": ["c"]}
    assert sorted(p.stem for p in (tmp_path / "shard-00000" / "episodes").glob("*.h5")) == [
        "a",
        "b",
    ]
    assert verify(tmp_path) == []

    # A file the manifest does not list is reported and never trained on.
    stray = tmp_path / "shard-00001" / "episodes" / "zz.h5"
    stray.write_bytes((tmp_path / "shard-00000" / "episodes" / "a.h5").read_bytes())
    assert verify(tmp_path) == [f"{stray}: not in the manifest (left from an earlier conversion)"]
    processor = small_model(views=("agentview",)).processor
    stream = ShardStream(tmp_path, processor, batch_size=4, shuffle_buffer=1)
    assert stream.episodes == {"shard-00000": ["a", "b"], "shard-00001": ["c"]}
    assert len(stream) == 3 and len(list(stream)) == 3  # 12 steps in batches of 4


def test_a_batch_mixes_many_episodes():
    """The measurement: 1024 episodes of 100 steps, a shuffle buffer of 256, batches of
    64. Reading episodes one after another gave 9.4 distinct episodes a batch (a uniform shuffle
    of all samples: about 62); interleaving the stream's default 512 open episodes must come
    near the uniform (measured: 60.2 on average, 54 at the least)."""
    import inspect

    from fourdvla.data.shards import ShardStream, interleaved, shuffled

    open_episodes = inspect.signature(ShardStream).parameters["open_episodes"].default
    lengths, batch, count = [100] * 1024, 64, 64 * 400
    rng = np.random.default_rng(0)
    order = list(shuffled(interleaved(lengths, rng, open_episodes), 256, count, rng))
    distinct = [len({e for e, _ in order[i : i + batch]}) for i in range(0, count, batch)]
    uniform = 1024 * (1 - (1 - 1 / 1024) ** batch)  # expected distinct of 64 uniform draws
    assert np.mean(distinct) > 0.95 * uniform and min(distinct) > 50
    # One episode at a time through the same buffer: the old order, far from mixed.
    blocks = iter([(e, t) for e in rng.permutation(1024) for t in range(100)])
    old = list(shuffled(blocks, 256, count, rng))
    assert np.mean([len({e for e, _ in old[i : i + batch]}) for i in range(0, count, batch)]) < 15


def test_interleaving_visits_every_step_once_per_pass():
    from fourdvla.data.shards import interleaved

    lengths = [3, 1, 0, 7, 5]
    pairs = list(interleaved(lengths, np.random.default_rng(1), 2))
    assert sorted(pairs) == [(e, t) for e, n in enumerate(lengths) for t in range(n)]
    again = list(interleaved(lengths, np.random.default_rng(1), 2))
    assert pairs == again  # deterministic given the generator: exact resume replays it
