"""Does a trained model read the robot frame from its 3D points? Two measurements on samples of
the run's own training data (its view pool and its chaos), both about the direction of the
predicted end-effector displacement in the xy plane of the robot base (the chunk's summed
translation; chaos turns the frame about base z, so that is the direction a frame change turns):

- **training fit**: each (trajectory, view) pair's labels are in a frame turned by its chaos
  angle theta. Angle psi between the prediction and the label in the robot's own frame, regressed
  on theta: slope 1 when the model follows each pair's frame, 0 when it predicts one direction
  for every frame (the mean label, all an RGB model can learn).
- **points turned**: the same samples with every camera pose, so every 3D point, turned further
  by delta about base z, the images unchanged. Angle between the prediction with delta and
  without, regressed on delta: slope 1 when the prediction turns with the points, as it must in
  a model that infers the frame from them; 0 when the points do not steer it.
- **offsets swapped** (chaos with rotation and translation): each pair's points are given
  another pair's translation, its own rotation kept. The angle psi regressed on both pairs'
  angles: a model that reads the rotation from the geometry keeps following its own pair; one
  that recognises pairs by their offset follows the donor's.

Samples are spread evenly over the data; those with the smaller half of label displacements
(waiting, grasping) are left out, since their direction is noise. Angles are in degrees.
``--chaos-seed`` draws every pair a frame the model never trained in: the training-fit slope then
says whether it reads a new frame, not whether it remembers its training ones.

    fourdvla probe frame_tracking outputs/experiments/spatial/runs/{3d,rgb}_level3_seed0 \
        --out results/diagnostics/frame_tracking_seed0.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fourdvla.data.chaos import FrameChaos
from fourdvla.data.dataset import EpisodeDataset
from fourdvla.experiments.probes import run_data, run_recipe
from fourdvla.geometry import change_robot_frame
from fourdvla.model import FourDVLA

DELTAS_DEG = (-90.0, -45.0, 45.0, 90.0)


@dataclass(frozen=True)
class TurnedPoints:
    """A run's chaos with every camera pose turned by a further ``delta_deg`` degrees about the
    base z axis (so the 3D points turn; the images and the labels do not)."""

    chaos: FrameChaos
    delta_deg: float

    def actions(self, episode: str, camera: str, actions, action_rotation: str) -> np.ndarray:
        return self.chaos.actions(episode, camera, actions, action_rotation)

    def camera(self, episode: str, camera: str, view: dict) -> dict:
        moved = self.chaos.camera(episode, camera, view)
        turn = Rotation.from_euler("z", self.delta_deg, degrees=True)
        pose = change_robot_frame(turn, np.zeros(3), cam_to_base=moved["cam_to_base"]).cam_to_base
        return {**moved, "cam_to_base": pose.astype(moved["cam_to_base"].dtype)}


@dataclass(frozen=True)
class SwappedOffsets:
    """A run's chaos with each pair's camera poses given another pair's translation (metres, base
    frame; ``donor``: pair -> donor pair), its own rotation kept: the 3D points of one pair carry
    the offset by which a per-pair lookup would recognise the donor. Labels as the run's."""

    chaos: FrameChaos
    donor: dict[tuple[str, str], tuple[str, str]]

    def actions(self, episode: str, camera: str, actions, action_rotation: str) -> np.ndarray:
        return self.chaos.actions(episode, camera, actions, action_rotation)

    def camera(self, episode: str, camera: str, view: dict) -> dict:
        q, _ = self.chaos.frame(episode, camera)
        _, t = self.chaos.frame(*self.donor[episode, camera])
        pose = change_robot_frame(q, t, cam_to_base=view["cam_to_base"]).cam_to_base
        return {**view, "cam_to_base": pose.astype(view["cam_to_base"].dtype)}


def z_angle(q: Rotation) -> float:
    """The angle (degrees) of a rotation about base z."""
    return float(q.as_euler("xyz", degrees=True)[2])


def xy_angle(displacement: np.ndarray) -> np.ndarray:
    """(N, >=2) displacements -> their direction in the base xy plane, degrees."""
    return np.degrees(np.arctan2(displacement[:, 1], displacement[:, 0]))


def wrap(angle: np.ndarray) -> np.ndarray:
    """Degrees into [-180, 180)."""
    return (np.asarray(angle) + 180.0) % 360.0 - 180.0


def slopes(y: np.ndarray, *columns: np.ndarray) -> list[tuple[float, float]]:
    """Least-squares slopes of y on the columns, through the origin (every regressor is an
    angle whose 0 leaves the reference unchanged), each with its standard error."""
    x = np.stack(columns, axis=1)
    coefficients, *_ = np.linalg.lstsq(x, y, rcond=None)
    residual = y - x @ coefficients
    variance = residual @ residual / max(len(y) - x.shape[1], 1)
    errors = np.sqrt(np.diag(variance * np.linalg.inv(x.T @ x)))
    return [(float(c), float(e)) for c, e in zip(coefficients, errors, strict=True)]


def predict_displacements(model: FourDVLA, data: EpisodeDataset, indices, batch: int) -> np.ndarray:
    """The chunk's summed predicted translation (N, 3) in the data's frame, in the raw action
    units (LIBERO's OSC deltas: one scale for x and y, so the xy direction is the frame's)."""
    out = []
    with torch.no_grad():
        for start in range(0, len(indices), batch):
            inputs = model.processor.collate([data[int(i)] for i in indices[start : start + batch]])
            prediction = model(dataclasses.replace(inputs, actions=None)).prediction.float()
            raw = data.normalizer.unnormalize(prediction.numpy())
            out.append(raw[:, :, :3].sum(axis=1))
    return np.concatenate(out)


def measure(
    run: Path, store: Path, samples: int, ablate: bool, batch: int, chaos_seed: int | None = None
) -> dict:
    """``chaos_seed``: draw the pairs' frames with this seed instead of the run's (frames the
    model never trained in, on the same images: does it read a new frame?)."""
    model = FourDVLA.from_pretrained(run / "model", **({"spatial": False} if ablate else {}))
    model.eval()
    recipe = run_recipe(run)
    chaos = FrameChaos(
        recipe.chaos_rotation_deg,
        recipe.chaos_translation_m,
        recipe.seed if chaos_seed is None else chaos_seed,
    )
    data = run_data(run, model.processor, store, chaos)
    chunk = model.config.chunk

    # Labels: the chunk's summed translation in the robot's own frame and the pair's angle.
    candidates = np.linspace(0, len(data) - 1, samples).astype(int)
    own, theta = [], []
    for i in candidates:
        name, camera, t = data.locate_source(int(i))
        labels = data.actions(name, camera)  # in the pair's frame: turned back below
        steps = np.minimum(t + np.arange(chunk), len(labels) - 1)
        q, _ = chaos.frame(name, camera)
        own.append(q.inv().apply(labels[steps, :3].sum(axis=0)))
        theta.append(z_angle(q))
    own, theta = np.array(own), np.array(theta)
    magnitude = np.linalg.norm(own[:, :2], axis=1)
    keep = magnitude >= np.median(magnitude)
    indices, own, theta = candidates[keep], own[keep], theta[keep]

    predicted = predict_displacements(model, data, indices, batch)
    psi = wrap(xy_angle(predicted) - xy_angle(own))
    fit = slopes(psi, theta)[0] if np.any(theta) else None
    result = {
        "run": run.name,
        "ablated": ablate,
        "spatial": model.spatial_embedding is not None,
        "chaos_rotation_deg": chaos.rotation_deg,
        "chaos_seed": chaos.seed,
        "frames": "trained" if chaos.seed == recipe.seed else "held out",
        "samples": len(indices),
        "training_fit_slope": fit[0] if fit else None,
        "training_fit_slope_se": fit[1] if fit else None,
        "training_fit_mean_abs_error_deg": float(np.abs(wrap(psi - theta)).mean()),
    }

    def predicted_angle(frames) -> np.ndarray:
        """The prediction's xy angle on the same samples with ``frames`` in place of the chaos."""
        moved = run_data(run, model.processor, store, frames)
        return xy_angle(predict_displacements(model, moved, indices, batch))

    if model.spatial_embedding is not None:
        turned = []
        for delta in DELTAS_DEG:
            response = predicted_angle(TurnedPoints(chaos, delta))
            turned.append((delta, wrap(response - xy_angle(predicted))))
        deltas = np.concatenate([np.full(len(r), d) for d, r in turned])
        responses = np.concatenate([r for _, r in turned])
        [(result["points_turned_slope"], result["points_turned_slope_se"])] = slopes(
            responses, deltas
        )
        result["points_turned_mean_deg"] = {
            str(int(d)): float(np.mean(r)) for d, r in turned
        }  # the mean turn of the prediction per delta
    if model.spatial_embedding is not None and chaos.translation_m > 0 and np.any(theta):
        # Each pair takes the translation of the pair half the list away (a different episode).
        sources = data.sources
        donor = {p: sources[(i + len(sources) // 2) % len(sources)] for i, p in enumerate(sources)}
        theta_donor = np.array(
            [z_angle(chaos.frame(*donor[data.locate_source(int(i))[:2]])[0]) for i in indices]
        )
        psi_swapped = wrap(predicted_angle(SwappedOffsets(chaos, donor)) - xy_angle(own))
        (own_slope, own_error), (donor_slope, donor_error) = slopes(psi_swapped, theta, theta_donor)
        result["offsets_swapped"] = {
            "own_rotation_slope": own_slope,
            "own_rotation_slope_se": own_error,
            "donor_rotation_slope": donor_slope,
            "donor_rotation_slope_se": donor_error,
            "mean_abs_change_deg": float(np.abs(wrap(psi_swapped - psi)).mean()),
        }
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders")
    parser.add_argument("--store", type=Path, help="the runs' episode store (default: their own)")
    parser.add_argument("--samples", type=int, default=160, help="before the half left out")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument(
        "--ablate", action="store_true", help="also each 3d run with its embedding removed"
    )
    parser.add_argument(
        "--chaos-seed", type=int, help="frames drawn with this seed (default: the run's own)"
    )
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    rows = []
    for run in args.runs:
        rows.append(measure(run, args.store, args.samples, False, args.batch, args.chaos_seed))
        if args.ablate and rows[-1]["spatial"]:
            rows.append(measure(run, args.store, args.samples, True, args.batch, args.chaos_seed))
    print(
        f"{'run':<24} {'ablated':>7} {'fit slope':>12} {'fit err':>8} {'turn slope':>10} "
        f"{'swapped: own':>13} {'donor':>12}"
    )
    for r in rows:
        fit = r["training_fit_slope"]
        fit = "-" if fit is None else f"{fit:.2f} ± {r['training_fit_slope_se']:.2f}"
        turn = f"{r['points_turned_slope']:.2f}" if "points_turned_slope" in r else "-"
        own = donor = "-"
        if "offsets_swapped" in r:
            o = r["offsets_swapped"]
            own = f"{o['own_rotation_slope']:.2f} ± {o['own_rotation_slope_se']:.2f}"
            donor = f"{o['donor_rotation_slope']:.2f} ± {o['donor_rotation_slope_se']:.2f}"
        error = r["training_fit_mean_abs_error_deg"]
        print(
            f"{r['run']:<24} {r['ablated']!s:>7} {fit:>12} {error:>7.1f}° {turn:>10} "
            f"{own:>13} {donor:>12}"
        )
    if args.out:
        config = {**vars(args), "runs": [str(r) for r in args.runs], "store": str(args.store or "")}
        config["out"] = str(args.out)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"args": config, "results": rows}, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
