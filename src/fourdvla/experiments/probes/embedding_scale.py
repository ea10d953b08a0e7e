"""How large a trained model's spatial embedding E_S(P) is next to the vision features E(I) it is
added to (``FourDVLA.spatial_tokens``): the mean over patches of ||E_S(p)|| / mean ||E(I)||, on
samples of the run's own training data (its view pool and chaos). The embedding's last layer
starts at zero, so this says how far training moved it; with ``--ablate`` results beside it, it
helps read whether a model uses its 3D input. A large embedding need not carry geometry, so two
shares beside it say how much of it depends on where a point is:

- **varying**: mean ||E_S(p) - mean_p E_S|| / mean ||E_S(p)|| over a sample's patches (0 for an
  embedding that is the same everywhere, a learnt bias);
- **turned**: mean ||E_S(R p) - E_S(p)|| / mean ||E_S(p)||, R a turn of 90 degrees about the
  robot base's z axis (points in metres, robot base frame): the change the frame-tracking probe's
  turn makes to what the model reads (0 for an embedding blind to the frame's orientation).

    fourdvla probe embedding_scale outputs/experiments/spatial/runs/3d_level0_seed0 ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fourdvla.experiments.probes import run_data
from fourdvla.model import FourDVLA

TURN = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # about robot base z


def measures(embedding, points: torch.Tensor, features: torch.Tensor) -> dict[str, float]:
    """One sample's ratios: ``embedding`` maps (N, 3) points (metres, robot base frame) to (N, D)
    embeddings, ``points`` are the sample's valid patch points, ``features`` its (M, D) vision
    features."""
    embedded = embedding(points)
    turned = embedding(points @ torch.as_tensor(TURN, dtype=points.dtype).T)
    size = embedded.norm(dim=-1).mean()
    return {
        "ratio": float(size / features.norm(dim=-1).mean()),
        "varying": float((embedded - embedded.mean(dim=0)).norm(dim=-1).mean() / size),
        "turned": float((turned - embedded).norm(dim=-1).mean() / size),
    }


def scale(run: Path, store: Path, samples: int) -> dict:
    """Per-sample ratios for the run folder ``run`` (its ``model/`` and ``recipe.json``)."""
    model = FourDVLA.from_pretrained(run / "model").eval()
    if model.spatial_embedding is None:
        raise ValueError(f"{run}: the model has no spatial embedding")
    data = run_data(run, model.processor, store)
    rows = []
    with torch.no_grad():
        for i in np.linspace(0, len(data) - 1, samples).astype(int):
            view = data[int(i)].current[0]
            features = model.encode_images(view.pixels[None].to(model.dtype))[0]
            points = view.points.reshape(-1, 3)[view.point_mask.reshape(-1)].to(model.dtype)
            rows.append(measures(model.spatial_embedding, points, features))
    ratios = [r["ratio"] for r in rows]
    return {
        "run": run.name,
        "mean": float(np.mean(ratios)),
        "min": min(ratios),
        "max": max(ratios),
        "varying": float(np.mean([r["varying"] for r in rows])),
        "turned": float(np.mean([r["turned"] for r in rows])),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of the 3d arm")
    parser.add_argument("--store", type=Path, help="the runs' episode store (default: their own)")
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    rows = [scale(run, args.store, args.samples) for run in args.runs]
    for r in rows:
        print(
            f"{r['run']}: ||E_S|| / ||E(I)|| = {r['mean']:.3f} ({r['min']:.3f}-{r['max']:.3f}), "
            f"varying {r['varying']:.3f}, turned 90 deg {r['turned']:.3f}"
        )
    if args.out:
        args.out.write_text(
            json.dumps(
                {
                    "args": {
                        **vars(args),
                        "runs": [str(r) for r in args.runs],
                        "store": str(args.store or ""),
                        "out": str(args.out),
                    },
                    "results": rows,
                },
                indent=2,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
