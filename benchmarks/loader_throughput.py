"""Training-data loading speed against the training step it feeds, in one run.

Builds an episode store of synthetic calibrated RGB-D episodes at 448 x 448 and loads the
paper's fine-tuning input from it: the current frame at 448 x 448 plus 5 history frames at
224 x 224 chosen by memory bank sampling over a window of 20, RGB-D, random crops on. Reports
samples per second with 0, 1 and 2 DataLoader workers, next to the training step time (forward,
backward, AdamW) of the tiny model and of the InternVL2.5-1B architecture (random init, bf16) on
the same batches.

    python benchmarks/loader_throughput.py --out benchmarks/results/loader_throughput.json
    python benchmarks/loader_throughput.py --skip-1b      # without the (slow on CPU) 1B step
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import harness
import numpy as np
import torch

from fourdvla.data.dataset import EpisodeDataset
from fourdvla.data.episode import Episode
from fourdvla.data.store import EpisodeStore
from fourdvla.model import FourDVLA
from fourdvla.synthetic import synthetic_episode

RECIPE = {"current_size": (448, 448), "history_size": (224, 224), "window": 20, "num_frames": 6}


def build_store(
    root: Path,
    episodes: int,
    steps: int,
    size: tuple[int, int] = (448, 448),
    cameras: tuple[str, ...] = ("agentview",),
) -> EpisodeStore:
    """``episodes`` episodes of ``steps`` frames at ``size`` from each of ``cameras`` (one
    rendering reused for every camera and episode: the content does not change the loading
    cost). Actions are axis-angle deltas (``action_rotation`` "rotvec"), so chaos can move them."""
    observations = synthetic_episode(steps=steps, size=size, views=("agentview",))
    camera = {
        key: np.stack([o["cameras"]["agentview"][key] for o in observations])
        for key in ("rgb", "depth", "K", "cam_to_base")
    }
    store = EpisodeStore(root, create=True)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        actions = rng.normal(0, 0.3, (steps, 7)).astype(np.float32)
        actions[:, 6] = rng.integers(0, 2, steps)
        store.write(
            f"ep{e:03d}",
            Episode(
                observations[0]["instruction"],
                actions,
                dict.fromkeys(cameras, camera),
                np.arange(steps) / 20.0,
                metadata={"action_rotation": "rotvec"},
            ),
        )
    return store


def loader_rate(dataset, workers: int, batch: int, batches: int) -> float:
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch,
        shuffle=True,
        num_workers=workers,
        collate_fn=dataset.collate,
        persistent_workers=workers > 0,
    )
    it = iter(loader)
    next(it)  # worker start-up is not loading
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * batch / (time.perf_counter() - start)


def step_time(model, batch, repeats: int) -> float:
    """Median seconds of one training step (forward, backward, AdamW) on ``batch``."""
    model.train()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    inputs = batch.to(dtype=model.dtype)
    times = []
    for _ in range(repeats + 1):
        tick = time.perf_counter()
        loss = model(inputs).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - tick)
    return statistics.median(times[1:])


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--batches", type=int, default=6, help="timed batches per setting")
    parser.add_argument("--skip-1b", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(2)

    with tempfile.TemporaryDirectory() as root:
        store = build_store(Path(root), args.episodes, args.steps)
        tiny = FourDVLA.from_preset("tiny", **RECIPE)
        dataset = EpisodeDataset(store, tiny.processor, augment=True)
        rates = {w: loader_rate(dataset, w, args.batch, args.batches) for w in (0, 1, 2)}
        batch = dataset.collate([dataset[i] for i in range(5, 5 + args.batch)])
        history = int(batch.history_valid.sum()) / args.batch
        results = {"loader_samples_per_s": rates, "history_frames_per_sample": history}
        results["tiny_step_s_per_sample"] = step_time(tiny, batch, repeats=3) / args.batch
        if not args.skip_1b:
            big = FourDVLA.from_preset("internvl2.5-1b", dtype=torch.bfloat16, **RECIPE)
            one = dataset.collate([dataset[9]])
            results["internvl2.5-1b_step_s_per_sample"] = step_time(big, one, repeats=1)

    print(f"\ninput: 1 x 448 + {history:.1f} x 224 RGB-D history frames per sample, random crops")
    for workers, rate in rates.items():
        print(f"loader, {workers} workers: {rate:7.1f} samples/s ({1e3 / rate:6.1f} ms/sample)")
    print(
        f"tiny model training step: {1e3 * results['tiny_step_s_per_sample']:.1f} ms/sample "
        f"(batch {args.batch})"
    )
    if "internvl2.5-1b_step_s_per_sample" in results:
        step = results["internvl2.5-1b_step_s_per_sample"]
        print(
            f"InternVL2.5-1B training step (bf16, batch 1): {step:.2f} s/sample; one loader "
            f"worker supplies a sample in {1 / rates[1]:.3f} s = "
            f"{(1 / rates[1]) / step:.1%} of it"
        )
    harness.write(args.out, args, results)


if __name__ == "__main__":
    main()
