"""Closed-loop evaluation on a device through the library: a random-init checkpoint saved first,
then ``evaluate_libero`` with ``EvalSettings(device=..., dtype=...)``, its simulator workers on
the CPU and, on a GPU (or with ``--batched``), one batched model behind them
(``fourdvla.eval.batched``).

An untrained model fails every episode, so each runs to the step limit: the figures are the
evaluation's own speed (episodes and policy steps per second, wall clock, model loading and
worker start-up included), what the model's process did (``model_host``: its batches, and the
seconds spent preparing inputs, in forward passes and in history encodes), and the protocol
eval_info.json records (path, device, dtype). Writes JSON with ``--out``.

    python benchmarks/eval_throughput.py --device cuda --workers 8 --out eval_gpu.json
    python benchmarks/eval_throughput.py --device cpu --batched --episodes 2 --max-steps 2
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import harness


def checkpoint(args, folder: Path) -> Path:
    """A random-init model of ``--preset`` (LIBERO's front and wrist views) saved to ``folder``."""
    from fourdvla.model import FourDVLA

    size = (args.current, args.current)
    half = (args.current // 2, args.current // 2)
    model = FourDVLA.from_preset(
        args.preset,
        views=("agentview", "robot0_eye_in_hand"),
        current_size=size,
        history_size=half,
        window=args.window,
        num_frames=args.num_frames,
    )
    path = folder / "model"
    model.save_pretrained(path)
    return path


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--device", default="cuda", help="cpu, cuda or cuda:N")
    parser.add_argument("--dtype", default="auto", help="auto, float32, bfloat16 or float16")
    parser.add_argument("--batched", action="store_true", help="the batched path on a CPU too")
    parser.add_argument("--preset", default="tiny", help="the random-init architecture")
    parser.add_argument("--current", type=int, default=112, help="current view size (pixels)")
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--num-frames", type=int, default=3, help="k: frames the model sees")
    parser.add_argument("--workers", type=int, default=4, help="simulator worker processes")
    parser.add_argument("--episodes", type=int, default=8, help="init states 0..n-1 of task 0")
    parser.add_argument("--max-steps", type=int, default=30, help="policy steps per episode")
    parser.add_argument("--size", type=int, default=128, help="rendered image size (pixels)")
    args = parser.parse_args()
    from fourdvla.eval import EvalSettings, evaluate_libero

    with tempfile.TemporaryDirectory() as tmp:
        tick = time.perf_counter()
        path = checkpoint(args, Path(tmp))
        saved = time.perf_counter() - tick
        settings = EvalSettings(
            path,
            Path(tmp) / "eval",
            height=args.size,
            width=args.size,
            hard_reset=False,
            max_steps=args.max_steps,
            device=args.device,
            dtype=args.dtype,
            batched=True if args.batched else None,
            videos_per_task=0,
        )
        tick = time.perf_counter()
        info = evaluate_libero(
            settings,
            tasks=[0],
            init_states=range(args.episodes),
            seeds=[0],
            workers=args.workers,
            progress=False,
        )
        wall = time.perf_counter() - tick
    overall, protocol = info["overall"], info["protocol"]
    steps = sum(e["steps"] for e in info["per_episode"])
    results = {
        "complete": overall["complete"],
        "n_episodes": overall["n_episodes"],
        "n_crashed": overall["n_crashed"],
        "errors": overall["errors"][:3] + [{"worker": e} for e in overall["worker_errors"]],
        "policy_steps": steps,
        "wall_s": wall,
        "checkpoint_saved_s": saved,
        "episodes_per_s": overall["n_episodes"] / wall,
        "policy_steps_per_s": steps / wall,
        "inference": protocol["inference"],
        "device": protocol["device"],
        "model_dtype": protocol["model_dtype"],
        "model_host": protocol.get("model_host"),
    }
    print(
        f"{results['n_episodes']} episodes, {steps} policy steps in {wall:.1f} s "
        f"({results['policy_steps_per_s']:.1f} steps/s) on the {results['inference']} path, "
        f"{results['device']}, {results['model_dtype']}; model host: {results['model_host']}"
    )
    harness.write(args.out, args, results)
    if not overall["complete"] or overall["n_crashed"]:
        raise SystemExit(f"the evaluation did not run every episode: {results['errors']}")


if __name__ == "__main__":
    main()
