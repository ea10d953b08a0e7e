"""How well each trained action head predicts its own training data: a check that tells a head
that did not learn from one that learned but fails closed loop. For samples spread over the
store, each model predicts its chunk (the heads' inference path: MLP regression, greedy
autoregressive decoding, DDIM sampling) and the script compares it with the sample's targets,
in the normalised units the heads share ([-1, 1] between the 1st and 99th percentiles of each
dimension): mean absolute error of translation and rotation over the chunk, and how often the
gripper decision (score > 0: closed) matches the label. ``--diffusion-steps`` samples a
diffusion head with another number of DDIM steps: a noise predictor that is right everywhere
does no worse with more.

    fourdvla probe head_fit \
        outputs/experiments/history/runs/{mbs,autoregressive,diffusion}_seed0 \
        --out results/diagnostics/head_fit_seed0.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from fourdvla.experiments.probes import run_data
from fourdvla.model import FourDVLA
from fourdvla.model.configuration import FourDVLAConfig


def measure(run: Path, store: Path, samples: int, diffusion_steps: int | None = None) -> dict:
    """``diffusion_steps``: DDIM steps for a diffusion head (None: the model's own)."""
    changes = {}
    if diffusion_steps and FourDVLAConfig.load(run / "model" / "config.json").head == "diffusion":
        changes["diffusion_inference_steps"] = diffusion_steps
    model = FourDVLA.from_pretrained(run / "model", **changes).eval()
    torch.manual_seed(0)  # the diffusion head samples from noise: the same draws every run
    data = run_data(run, model.processor, store)
    errors = {"translation": [], "rotation": [], "gripper_agrees": []}
    with torch.no_grad():
        for i in np.linspace(0, len(data) - 1, samples).astype(int):
            inputs = model.processor.collate([data[int(i)]])
            targets = inputs.actions[0].float()
            prediction = model(dataclasses.replace(inputs, actions=None)).prediction[0].float()
            errors["translation"].append(float((prediction[:, :3] - targets[:, :3]).abs().mean()))
            errors["rotation"].append(float((prediction[:, 3:6] - targets[:, 3:6]).abs().mean()))
            agrees = (prediction[:, 6] > 0) == (targets[:, 6] > 0.5)
            errors["gripper_agrees"].append(float(agrees.float().mean()))
    return {
        "run": run.name,
        "head": model.config.head,
        "samples": samples,
        "diffusion_inference_steps": model.config.diffusion_inference_steps,
        **{key: float(np.mean(values)) for key, values in errors.items()},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="trained run folders")
    parser.add_argument("--store", type=Path, help="the runs' episode store (default: their own)")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument(
        "--diffusion-steps", type=int, help="DDIM steps for diffusion heads (default: their own)"
    )
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    results = []
    print(f"{'run':<22} {'head':<15} {'translation MAE':>16} {'rotation MAE':>13} {'gripper':>8}")
    for run in args.runs:
        r = measure(run, args.store, args.samples, args.diffusion_steps)
        results.append(r)
        print(
            f"{r['run']:<22} {r['head']:<15} {r['translation']:>16.3f} {r['rotation']:>13.3f} "
            f"{r['gripper_agrees']:>8.0%}"
        )
    if args.out:
        Path(args.out).write_text(
            json.dumps({"store": str(args.store or ""), "runs": results}, indent=1)
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
