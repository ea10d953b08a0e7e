"""Loading samples from a store of many episodes: readers kept open 64 against the default.

A pretraining corpus is many short episodes read in random order, so a loader that keeps
fewer episode files open than the store holds reopens one for most samples, and each reopen
reads the file's header and runs its checks. This measures samples per second, in one process
and one run, with ``open_files`` 64 and with the default (``max_open_files()``), on the
pretraining corpus's store (``--store``) or on a synthetic store of ``--episodes`` episodes of
three 128 x 128 RGB-D cameras. Samples are the tiny model's (RGB-D, memory bank sampling over
its window), the primary view drawn from every camera of the store, coordinate chaos on, as
pretraining reads them; every episode is read once before the timing (a loader worker's steady
state within an epoch).

    python benchmarks/corpus_loader.py --out benchmarks/results/corpus_loader.json
    python benchmarks/corpus_loader.py --store outputs/experiments/pretrain/episodes-<hash>
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import harness
import numpy as np
import torch
from loader_throughput import build_store

from fourdvla.data.chaos import FrameChaos
from fourdvla.data.dataset import EpisodeDataset, max_open_files
from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA

CAMERAS = ("view_a", "view_b", "view_c")


def samples_per_s(store: EpisodeStore, open_files: int, samples: int) -> float:
    cameras = sorted({c for entry in store.index.values() for c in entry["cameras"]})
    model = FourDVLA.from_preset("tiny", views=(cameras[0],))
    dataset = EpisodeDataset(
        store,
        model.processor,
        augment=True,
        view_pool=cameras,
        chaos=FrameChaos(rotation_deg=180.0, translation_m=0.5),
        open_files=open_files,
    )
    for name in dataset.episodes:  # every file opened once (and, past open_files, closed)
        dataset[dataset.episode_indices(dataset.episodes.index(name))[0]]
    order = np.random.default_rng(0).permutation(len(dataset))[:samples]
    start = time.perf_counter()
    for index in order:
        dataset[int(index)]
    return samples / (time.perf_counter() - start)


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--store", help="an existing episode store (default: a synthetic one)")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--samples", type=int, default=640, help="timed samples per setting")
    args = parser.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as root:
        store = (
            EpisodeStore(args.store)
            if args.store
            else build_store(Path(root), args.episodes, args.steps, (128, 128), CAMERAS)
        )
        default = max_open_files()
        rates = {n: samples_per_s(store, n, args.samples) for n in (64, default)}
        episodes = len(store.index)

    print(f"\n{episodes} episodes, {args.samples} samples in random order, one process")
    for n, rate in rates.items():
        print(f"open_files {n:5d}: {rate:7.1f} samples/s ({1e3 / rate:5.1f} ms/sample)")
    print(f"ratio: {rates[default] / rates[64]:.2f}x")
    results = {
        "episodes": episodes,
        "samples_per_s": {str(n): rate for n, rate in rates.items()},
        "default_open_files": default,
        "ratio": rates[default] / rates[64],
    }
    harness.write(args.out, args, results)


if __name__ == "__main__":
    main()
