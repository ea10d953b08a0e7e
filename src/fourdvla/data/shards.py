"""Sharded conversion at DROID's scale, and training samples streamed per rank.

A sharded dataset is a folder of episode stores with a manifest:

```
out/
  manifest.json        format, the conversion's settings, one entry per shard, totals
  conversion_report.json   per-episode results, skip reasons and the preprocessing counts
  shard-00000/         an EpisodeStore (store.json, index.jsonl, episodes/*.h5) ...
    shard.json         written last, when the shard is complete: its episodes with steps, bytes
                       and SHA-256, and the sources it skipped with their reasons
```

Conversion runs ``workers`` processes, each taking whole shards. Episodes are written atomically
by the store and a shard is complete once its ``shard.json`` exists, so an interrupted conversion
re-run with the same settings skips complete shards and, inside a partial one, the episodes
already written. ``verify`` recomputes the checksums.

``ShardStream`` feeds training: rank r of a job of R processes reads shards r, r + R, ... only,
its DataLoader workers split that rank's episodes, and every rank yields the same number of
samples per epoch (the smallest rank's), so no process waits on another at the end of an epoch.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.store import EpisodeStore
from fourdvla.durable import write_atomic
from fourdvla.jobs import error_reason, row, run
from fourdvla.normalize import ActionNormalizer, ActionStatistics

MANIFEST = "manifest.json"
SHARD_FILE = "shard.json"
REPORT = "conversion_report.json"
FORMAT = "fourdvla.shards/1"


def _write_json(path: Path, data) -> None:
    """Atomic and durable (``durable.write_atomic``)."""
    write_atomic(path, json.dumps(data, indent=2, default=str))


def sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class ShardPlan:
    """One shard: its folder name and the sources (raw episode folders) it converts."""

    name: str
    sources: tuple[str, ...]


def plan_shards(sources: Sequence[str | Path], per_shard: int) -> list[ShardPlan]:
    """Deterministic shards of ``per_shard`` sources in the given order."""
    if per_shard < 1:
        raise ValueError(f"episodes_per_shard: must be at least 1, got {per_shard}")
    sources = [str(s) for s in sources]
    return [
        ShardPlan(f"shard-{i // per_shard:05d}", tuple(sources[i : i + per_shard]))
        for i in range(0, len(sources), per_shard)
    ]


def _convert_shard(plan: ShardPlan, resources, out: str, convert: Callable):
    """Convert one shard's sources, yielding a result row per source (``fourdvla.jobs``).
    ``convert(source) -> (Episode, counts)`` raises ValueError (or anything) with the reason to
    skip a source."""
    root = Path(out) / plan.name
    done = root / SHARD_FILE
    if done.exists():
        summary = json.loads(done.read_text())
        if tuple(summary["sources"]) == plan.sources:
            for kept in summary["rows"]:
                yield {
                    **kept,
                    "status": "present" if kept["status"] == "written" else kept["status"],
                }
            return
        shutil.rmtree(root)  # its sources changed: none of its old episodes belongs to it now
    store = EpisodeStore(root, create=True)
    rows = []
    for source in plan.sources:
        where = {"source": source, "shard": plan.name}
        try:
            name = convert.name(source)
            where["name"] = name
            if name in store:
                result = row("present", **where)
            else:
                episode, counts = convert(source)
                store.write(name, episode)
                result = row("written", **where, **counts)
            result.update(steps=store.index[name]["steps"], bytes=store.index[name]["bytes"])
            result["sha256"] = sha256(store.path(name))
        except Exception as exc:  # noqa: BLE001 - one bad episode is reported, the rest goes on
            reason = str(exc) if isinstance(exc, ValueError) else error_reason(exc)
            result = row("skipped", reason, **where)
        rows.append(result)
        yield result
    _write_json(done, {"sources": list(plan.sources), "rows": rows})


def run_sharded(
    plans: Sequence[ShardPlan],
    out: str | Path,
    convert: Callable,
    settings: dict,
    workers: int = 1,
    progress: bool = True,
) -> dict:
    """Convert every shard with ``workers`` processes (one: in this process); write the
    manifest and the report.

    ``convert`` must pickle (a module-level class instance) and have ``name(source) -> str``.
    ``settings`` (JSON) is kept in the manifest; a re-run into the same folder must pass the same.
    Returns the report.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    previous = out / MANIFEST
    if previous.exists():
        old = json.loads(previous.read_text()).get("settings")
        if old != json.loads(json.dumps(settings, default=str)):
            raise ValueError(f"{out}: converted with other settings ({old}); use a new folder")
    _write_json(previous, {"format": FORMAT, "settings": settings, "shards": [], "complete": False})
    rows = []
    try:
        run(
            partial(_convert_shard, out=str(out), convert=convert),
            plans,
            workers=0 if workers <= 1 else workers,  # one: no process to start, nothing to pickle
            describe=lambda plan: {"shard": plan.name},
            progress=progress,
            desc="episodes",
            total=sum(len(p.sources) for p in plans),
            postfix=lambda rows: {"skipped": sum(r["status"] == "skipped" for r in rows)},
            on_row=rows.append,
        )
    finally:  # interrupted too: the manifest lists the shards completed so far
        report = write_manifest(out, plans, settings, rows)
    return report


def write_manifest(out: Path, plans: Sequence[ShardPlan], settings: dict, rows: list[dict]) -> dict:
    """The manifest from the shards' own files (the truth on disk) and the report from ``rows``."""
    shards = []
    for plan in plans:
        done = out / plan.name / SHARD_FILE
        if not done.exists():
            shards.append({"name": plan.name, "complete": False})
            continue
        kept = [
            r for r in json.loads(done.read_text())["rows"] if r["status"] in ("written", "present")
        ]
        shards.append(
            {
                "name": plan.name,
                "complete": True,
                "episodes": [{k: r[k] for k in ("name", "steps", "bytes", "sha256")} for r in kept],
                "steps": sum(r["steps"] for r in kept),
                "bytes": sum(r["bytes"] for r in kept),
            }
        )
    complete = all(s["complete"] for s in shards)
    status = Counter(r["status"] for r in rows)
    reasons = Counter(r["reason"] for r in rows if r["status"] == "skipped")
    report = {
        "sources": sum(len(p.sources) for p in plans),
        "written": status["written"],
        "present": status["present"],
        "skipped": status["skipped"],
        "failed": status["failed"],  # shards whose worker died: converted again on a re-run
        "reasons": dict(reasons),
        "complete": complete,
        "rows": rows,
    }
    for key in ("stationary_removed", "downsampled_away", "frames_recorded"):
        report[key] = sum(r.get(key, 0) for r in rows)
    manifest = {
        "format": FORMAT,
        "settings": settings,
        "complete": complete,
        "shards": shards,
        "episodes": sum(len(s.get("episodes", [])) for s in shards),
        "steps": sum(s.get("steps", 0) for s in shards),
        "bytes": sum(s.get("bytes", 0) for s in shards),
    }
    _write_json(out / MANIFEST, manifest)
    _write_json(out / REPORT, report)
    return report


def read_manifest(root: str | Path) -> dict:
    path = Path(root) / MANIFEST
    if not path.exists():
        raise ValueError(f"{root}: no {MANIFEST} (not a sharded dataset)")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown format {manifest.get('format')!r}")
    return manifest


def is_sharded(root: str | Path) -> bool:
    return (Path(root) / MANIFEST).exists()


def verify(root: str | Path) -> list[str]:
    """Problems found: missing episode files, checksum mismatches and episode files the manifest
    does not list (empty when all is well)."""
    root = Path(root)
    problems = []
    for shard in read_manifest(root)["shards"]:
        if not shard["complete"]:
            problems.append(f"{shard['name']}: incomplete")
            continue
        for entry in shard["episodes"]:
            path = root / shard["name"] / "episodes" / f"{entry['name']}.h5"
            if not path.exists():
                problems.append(f"{path}: missing")
            elif sha256(path) != entry["sha256"]:
                problems.append(f"{path}: checksum mismatch")
        listed = {entry["name"] for entry in shard["episodes"]}
        for path in sorted((root / shard["name"] / "episodes").glob("*.h5")):
            if path.stem not in listed:
                problems.append(f"{path}: not in the manifest (left from an earlier conversion)")
    return problems


def interleaved(lengths: list[int], rng: np.random.Generator, open_episodes: int):
    """One pass over every step of episodes of ``lengths`` steps, as (episode, step) pairs: the
    episodes in a random order, ``open_episodes`` of them open at once, each pair drawn from a
    random open episode (its steps in a random order); an episode read to its end is replaced by
    the next. So consecutive samples come from many episodes, and none repeats within a pass."""
    order = iter(rng.permutation(len(lengths)).tolist())
    reading: list[tuple[int, list[int]]] = []
    while True:
        while len(reading) < open_episodes and (e := next(order, None)) is not None:
            reading.append((e, rng.permutation(lengths[e]).tolist()))
        if not reading:
            return
        k = int(rng.integers(len(reading)))
        e, steps = reading[k]
        if steps:
            yield e, steps.pop()
        else:  # read to its end: drop it without leaving a gap
            reading[k] = reading[-1]
            reading.pop()


def shuffled(source, buffer_size: int, count: int, rng: np.random.Generator):
    """``count`` items of ``source`` through a shuffle buffer of ``buffer_size``: exactly
    ``count`` are drawn, so within a pass of the source none repeats."""
    buffer, drawn = [], 0
    for _ in range(count):
        while len(buffer) < buffer_size and drawn < count:
            buffer.append(next(source))
            drawn += 1
        yield buffer.pop(int(rng.integers(len(buffer))))


class ShardStream(torch.utils.data.IterableDataset):
    """Training batches from the complete shards of a sharded dataset, for one rank.

    It yields whole collated batches (read it with ``DataLoader(stream, batch_size=None)``), so
    that however many loader workers split the rank's share, ``len()`` is the number of batches
    that come out.

    Args:
        root: the sharded dataset folder; processor: the model's processor.
        normalization: "droid_scale" (pretraining) or "bounds_q99" (statistics over all shards).
        augment: random crops as ``EpisodeDataset``; rank / world_size: this process's place in
            the job (shards rank, rank + world_size, ...); seed: shuffling and augmentation.
        batch_size: samples per yielded batch (this rank's share of a step).
        open_episodes: episodes read at once, interleaved sample by sample (``interleaved``):
            a batch mixes about this many episodes, not the few a buffer of consecutive
            samples holds (WebDataset's shard shuffle plus sample shuffle).
        shuffle_buffer: samples mixed before they are batched.
    """

    def __init__(
        self,
        root: str | Path,
        processor,
        normalization: str = "droid_scale",
        augment: bool = False,
        rank: int = 0,
        world_size: int = 1,
        seed: int = 0,
        batch_size: int = 1,
        open_episodes: int = 512,
        shuffle_buffer: int = 256,
    ):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in 0..{world_size - 1}")
        for name, value in (
            ("batch_size", batch_size),
            ("open_episodes", open_episodes),
            ("shuffle_buffer", shuffle_buffer),
        ):
            if value < 1:
                raise ValueError(f"{name}: must be >= 1, got {value}")
        self.root = Path(root)
        shards = [s for s in read_manifest(self.root)["shards"] if s["complete"] and s["episodes"]]
        if len(shards) < world_size:
            raise ValueError(
                f"{root}: {len(shards)} complete non-empty shards for {world_size} ranks; "
                "convert with fewer episodes per shard"
            )
        self.processor, self.augment, self.seed = processor, augment, seed
        self.rank, self.world_size = rank, world_size
        self.batch_size, self.shuffle_buffer = batch_size, shuffle_buffer
        self.open_episodes = open_episodes
        # The manifest, not the folders, says what a shard holds: a shard reconverted from
        # other sources may still have files from before.
        self.episodes = {
            s["name"]: [e["name"] for e in s["episodes"]] for s in shards[rank::world_size]
        }
        self.shards = list(self.episodes)
        per_rank = [sum(s["steps"] for s in shards[r::world_size]) for r in range(world_size)]
        self.length = min(per_rank) // batch_size
        stats = None
        if normalization == "bounds_q99":
            actions = []
            for shard in shards:
                store = EpisodeStore(self.root / shard["name"])
                for entry in shard["episodes"]:
                    with store.open(entry["name"]) as reader:
                        actions.append(reader.actions)
            stats = ActionStatistics.from_actions(np.concatenate(actions))
        self.normalizer = ActionNormalizer(normalization, stats)
        # Known here from the shards' indexes, so the trainer's summary has it whatever process
        # reads the episodes.
        self.skipped: list[tuple[str, str]] = []
        for shard, names in self.episodes.items():
            index = EpisodeStore(self.root / shard).index
            for name in names:
                missing = [v for v in processor.config.views if v not in index[name]["cameras"]]
                if missing:
                    self.skipped.append((name, f"no camera {missing}"))
        self._datasets = None
        self._epoch = 0

    def datasets(self) -> dict:
        """Shard name -> EpisodeDataset (opened lazily, in each worker)."""
        if self._datasets is None:
            self._datasets = {}
            for shard, names in self.episodes.items():
                ds = EpisodeDataset(
                    self.root / shard,
                    self.processor,
                    normalization="droid_scale",  # replaced below; computes no statistics
                    augment=self.augment,
                    episodes=names,
                    # Sample i of every shard would otherwise get the same crops.
                    seed=self.seed * 100_000 + int(shard.rsplit("-", 1)[-1]),
                )
                ds.normalizer = self.normalizer
                self._datasets[shard] = ds
        return self._datasets

    def __len__(self) -> int:
        """Batches per epoch: the same on every rank (the smallest rank's share), so DDP steps
        stay in lockstep."""
        return self.length

    def set_epoch(self, epoch: int) -> None:
        self._epoch = epoch

    def _samples(self, worker: int, workers: int):
        """(shard, sample index) pairs for this worker, in a shuffled, repeating order."""
        datasets = self.datasets()
        episodes = [(shard, i) for shard, ds in datasets.items() for i in range(len(ds.episodes))]
        if not episodes:
            reasons = sorted({reason for _, reason in self.skipped}) or ["no episodes"]
            raise ValueError(f"{self.root}: no usable episode for rank {self.rank}: {reasons}")
        mine = episodes[worker::workers] or episodes  # more workers than episodes: share them
        indices = [datasets[shard].episode_indices(i) for shard, i in mine]
        rng = np.random.default_rng([self.seed, self._epoch, self.rank, worker])
        while True:  # repeat until the quota is met: ranks yield equal counts
            for e, step in interleaved([len(r) for r in indices], rng, self.open_episodes):
                yield mine[e][0], indices[e][step]

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        batches = self.length // workers + (worker < self.length % workers)
        if batches == 0:
            return
        datasets = self.datasets()
        for ds in datasets.values():
            ds.set_epoch(self._epoch)
        rng = np.random.default_rng([self.seed, self._epoch, self.rank, worker, 1])
        source = self._samples(worker, workers)
        batch = []
        for shard, index in shuffled(source, self.shuffle_buffer, batches * self.batch_size, rng):
            batch.append(datasets[shard][index])
            if len(batch) == self.batch_size:
                yield self.processor.collate(batch)
                batch = []

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_datasets"] = None  # open files stay in the process that opened them
        return state
