"""Which history frames each sampler picks on the history experiment's training trajectories,
and what they show: no model, only the samplers (``fourdvla.sampling``) on each stored
episode's phi features, and the end-effector positions in the proprioception (metres, robot
base frame).

For every step t of every episode, each (sampler, window n, frames k) picks its offsets as in
training, and the script records:

- ``reach``: the oldest offset picked (frames back from t);
- ``moved_cm``: how far the end effector moved between the oldest picked frame and t;
- ``middle``: the offsets picked between the current and the oldest frame (Algorithm 1 always
  keeps the oldest frame of the window, as uniform sampling does, so these are where the two
  differ) and ``redundant_cm``: the smallest end-effector move between two consecutive picked
  frames (0: two of them show the arm in one place), ``max_cosine``: the largest phi similarity
  between two consecutive picked frames (what Algorithm 1 drives down);
- at the grasp pause (the ``CLOSE_STEPS`` steps from the first closed gripper label on, the arm
  still while the fingers close), ``pause_escape``: the fraction of those steps whose history
  holds a frame from before the pause, the one cue that tells "the grasp has just begun" from
  "the grasp is done, lift".

    fourdvla probe history_frames \
        --out results/diagnostics/history_frames.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
from collections import Counter
from pathlib import Path

import numpy as np

from fourdvla.data.store import EpisodeStore
from fourdvla.experiments.common import store_path
from fourdvla.experiments.history import HistoryProtocol
from fourdvla.experiments.registry import get
from fourdvla.model.configuration import DataNeeds, FourDVLAConfig
from fourdvla.sampling import cosine, history_offsets
from fourdvla.sim.expert import CLOSE_STEPS

# The history experiment's arms that differ in which frames they read: (sampler, n, k).
SAMPLERS = {
    "uniform": ("uniform", 10, 3),
    "mbs": ("mbs", 10, 3),
    "mbs_n5": ("mbs", 5, 3),
    "mbs_n20": ("mbs", 20, 3),
    "mbs_k2": ("mbs", 10, 2),
    "mbs_k5": ("mbs", 10, 5),
}


def data_needs(sampler: str, window: int, k: int) -> DataNeeds:
    """The sampling part of a tiny model's config with this sampler, n and k: what training
    and the policy read (``FourDVLAConfig.data_needs``)."""
    config = FourDVLAConfig.from_preset("tiny", sampler=sampler, window=window, num_frames=k)
    return config.data_needs()


def pause_steps(actions: np.ndarray) -> set[int]:
    """Steps of every grasp pause: CLOSE_STEPS from each change of the gripper label to closed
    (the expert holds the arm still while the fingers close)."""
    closed = actions[:, 6] > 0.5
    starts = [t for t in range(len(closed)) if closed[t] and (t == 0 or not closed[t - 1])]
    return {t for s in starts for t in range(s, min(s + CLOSE_STEPS, len(closed)))}


def measure(store: EpisodeStore, camera: str) -> dict:
    keys = ("reach", "moved_cm", "middle", "redundant_cm", "max_cosine", "pause_escape")
    rows = {name: {key: [] for key in keys} for name in SAMPLERS}
    needs = {arm: data_needs(*spec) for arm, spec in SAMPLERS.items()}
    for name in store.names():
        with store.open(name) as episode:
            phi, proprio, actions = episode.phi(camera), episode.proprio(), episode.actions
        if proprio is None:
            raise ValueError(f"{name}: no proprioception, so no end-effector positions")
        position = proprio[:, :3]
        pause = pause_steps(actions)
        first_pause = {t: max(s for s in pause if s <= t and s - 1 not in pause) for t in pause}
        for t in range(len(actions)):
            for arm in SAMPLERS:
                picked = history_offsets(needs[arm], phi[t::-1])  # newest first, as in training
                oldest = max(picked)
                rows[arm]["reach"].append(oldest)
                rows[arm]["moved_cm"].append(
                    100 * float(np.linalg.norm(position[t] - position[t - oldest]))
                )
                if len(picked) >= 3:  # a frame between the current and the oldest
                    rows[arm]["middle"].extend(picked[1:-1])
                if len(picked) >= 2:
                    pairs = list(itertools.pairwise(picked))
                    rows[arm]["redundant_cm"].append(
                        min(
                            100 * float(np.linalg.norm(position[t - a] - position[t - b]))
                            for a, b in pairs
                        )
                    )
                    rows[arm]["max_cosine"].append(
                        max(cosine(phi[t - a], phi[t - b]) for a, b in pairs)
                    )
                if t in pause:
                    escapes = any(t - j < first_pause[t] for j in picked)
                    rows[arm]["pause_escape"].append(escapes)
    return {
        arm: {
            "sampler": SAMPLERS[arm][0],
            "window": SAMPLERS[arm][1],
            "k": SAMPLERS[arm][2],
            "steps": len(r["reach"]),
            "mean_reach": statistics.mean(r["reach"]),
            "mean_moved_cm": statistics.mean(r["moved_cm"]),
            "middle_offsets": dict(sorted(Counter(r["middle"]).items())),
            "mean_redundant_cm": statistics.mean(r["redundant_cm"]),
            "mean_max_cosine": statistics.mean(r["max_cosine"]),
            "pause_steps": len(r["pause_escape"]),
            "pause_escape": statistics.mean(r["pause_escape"]),
        }
        for arm, r in rows.items()
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = store_path(Path(get("history").out()), HistoryProtocol().recording)
    parser.add_argument("--store", default=str(default), help="default: the history experiment's")
    parser.add_argument("--camera", default="agentview")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args(argv)
    results = measure(EpisodeStore(args.store), args.camera)
    header = f"{'arm':<9} {'n':>3} {'k':>2} {'reach':>6} {'moved cm':>9} {'redundant cm':>13} "
    print(header + f"{'max cos':>8} {'pause: history before it':>25}  middle offsets")
    for arm, r in results.items():
        middle = ", ".join(f"{j}: {c}" for j, c in r["middle_offsets"].items())
        print(
            f"{arm:<9} {r['window']:>3} {r['k']:>2} {r['mean_reach']:>6.2f} "
            f"{r['mean_moved_cm']:>9.2f} {r['mean_redundant_cm']:>13.2f} "
            f"{r['mean_max_cosine']:>8.3f} {r['pause_escape']:>17.0%} of {r['pause_steps']}"
            f"  {middle}"
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"store": args.store, "arms": results}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
