"""What a trained Adaptive Pooling model (``model.sampler=adaptive``) keeps of its history: on
samples of its training data, the frames and tokens ``history.adaptive_keep`` leaves, and the
pooled-feature cosine similarity of each history frame to the newest one, the number its 0.99
frame threshold is compared with. A model whose history frames are all alike by that measure
keeps only the newest one (offset 1), and reads almost no history.

    fourdvla probe adaptive_keep outputs/experiments/history/runs/adaptive_seed0
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from fourdvla.experiments.probes import run_data
from fourdvla.model import FourDVLA
from fourdvla.model.history import adaptive_keep, pool_grid


def history_tokens(model: FourDVLA, sample) -> tuple[torch.Tensor, list[int]]:
    """The (F, T, D) history tokens adaptive_keep reads in ``FourDVLA.forward`` (before the
    temporal code), newest first, and their offsets."""
    inputs = model.processor.collate([sample])
    valid = inputs.history_valid[0]
    if not valid.any():  # an episode's first step
        return torch.zeros(0), []
    if inputs.history_features is not None:  # the store's cached history features
        features = inputs.history_features[0][valid].to(model.dtype)
    else:
        features = model.encode_history(inputs.history_pixels[0][valid].to(model.dtype))
    tokens = model.spatial_tokens(
        features, inputs.history_points[0][valid], inputs.history_point_mask[0][valid]
    )
    cfg = model.config
    tokens = pool_grid(tokens, cfg.history_token_grid, cfg.history_pool)
    return tokens, inputs.history_offsets[0][valid].tolist()


def measure(run: Path, store: Path, samples: int) -> dict:
    model = FourDVLA.from_pretrained(run / "model").eval()
    cfg = model.config
    if cfg.sampler != "adaptive":
        raise ValueError(f"{run}: sampler {cfg.sampler!r}, not 'adaptive'")
    data = run_data(run, model.processor, store)
    frames_kept, tokens_kept, similarity, offsets_kept = Counter(), [], [], Counter()
    with torch.no_grad():
        for i in np.linspace(0, len(data) - 1, samples).astype(int):
            tokens, offsets = history_tokens(model, data[int(i)])
            if len(tokens) == 0:
                continue
            keep = adaptive_keep(
                tokens,
                cfg.adaptive_frame_threshold,
                cfg.adaptive_token_threshold,
                cfg.num_frames - 1,
            )
            frames = keep.any(dim=1)
            frames_kept[int(frames.sum())] += 1
            tokens_kept.append(float(keep.sum() / keep.shape[1]))  # in whole frames
            offsets_kept.update(o for o, k in zip(offsets, frames.tolist(), strict=True) if k)
            pooled = tokens.float().mean(dim=1)
            similarity += F.cosine_similarity(pooled[1:], pooled[:1], dim=-1).tolist()
    return {
        "run": run.name,
        "samples": sum(frames_kept.values()),
        "window": cfg.data_needs().window,
        "max_frames": cfg.num_frames - 1,
        "frame_threshold": cfg.adaptive_frame_threshold,
        "token_threshold": cfg.adaptive_token_threshold,
        "frames_kept": dict(sorted(frames_kept.items())),
        "offsets_kept": dict(sorted(offsets_kept.items())),
        "tokens_kept_in_frames_mean": float(np.mean(tokens_kept)),
        "similarity_to_newest": {
            "min": float(np.min(similarity)),
            "median": float(np.median(similarity)),
            "fraction_above_frame_threshold": float(
                np.mean(np.array(similarity) > cfg.adaptive_frame_threshold)
            ),
        },
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of the adaptive arm")
    parser.add_argument("--store", type=Path, help="the runs' episode store (default: their own)")
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    rows = [measure(run, args.store, args.samples) for run in args.runs]
    for r in rows:
        s = r["similarity_to_newest"]
        print(
            f"{r['run']}: frames kept {r['frames_kept']} (of at most {r['max_frames']}), offsets "
            f"kept {r['offsets_kept']}, tokens kept {r['tokens_kept_in_frames_mean']:.2f} "
            f"frames' worth; cosine to the newest frame: min {s['min']:.4f}, "
            f"median {s['median']:.4f}, "
            f"{s['fraction_above_frame_threshold']:.0%} above {r['frame_threshold']}"
        )
    if args.out:
        payload = {
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "results": rows,
        }
        payload["args"]["runs"] = [str(r) for r in args.runs]
        args.out.write_text(json.dumps(payload, indent=2) + "\n")


if __name__ == "__main__":
    main()
