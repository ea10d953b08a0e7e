"""Per-step latency and peak memory of FourDVLAPolicy.step, three ways, side by side.

- single frame: k = 1, the current frame only;
- MBS, no cache: memory bank sampling over a window of 20, 5 history frames + current, every kept
  history frame re-encoded by the vision tower at every step;
- MBS, cached: the same, with each frame's history features computed once, when it arrives.

All three run on one random-init model (the InternVL2.5-1B architecture by default, bf16, CPU)
and the same synthetic calibrated RGB-D episode. Latency: the three policies take turns on each
step in one process (rotating who goes first), so drift in the machine's speed hits them alike.
Peak memory: each configuration again in its own process, so each peak is its own. Also times
the components (vision tower per resolution, language model per prompt length). Prints a table
and the ratios to single frame; writes JSON with ``--out``.

    python benchmarks/step_latency.py                      # InternVL2.5-1B, bf16
    python benchmarks/step_latency.py --preset tiny --steps 4
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = {
    "single frame": {"num_frames": 1, "cache_history": True},
    "MBS, no cache": {"num_frames": 6, "cache_history": False},
    "MBS, cached": {"num_frames": 6, "cache_history": True},
}
WINDOW = 20


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def build(args: argparse.Namespace):
    import torch

    from fourdvla.model import FourDVLA

    torch.set_num_threads(args.threads)
    return FourDVLA.from_preset(
        args.preset,
        dtype=getattr(torch, args.dtype),
        views=tuple(args.views.split(",")),
        window=WINDOW,
        num_frames=6,
    ).eval()


def policy_for(model, name: str):
    """A policy of configuration ``name`` on ``model``'s weights (shared, not copied)."""
    from fourdvla.model import FourDVLA, FourDVLAProcessor
    from fourdvla.policy import FourDVLAPolicy

    setting = CONFIGS[name]
    config = model.config.replace(num_frames=setting["num_frames"])
    if config != model.config:
        processor = FourDVLAProcessor(config, model.processor.tokenizer)
        model = FourDVLA(config, model.vlm, processor)
    return FourDVLAPolicy(model, cache_history=setting["cache_history"])


def episode(args: argparse.Namespace, steps: int):
    from fourdvla.synthetic import synthetic_episode

    return synthetic_episode(steps=steps, size=(240, 320), views=tuple(args.views.split(",")))


def latency(args: argparse.Namespace) -> dict:
    model = build(args)
    names = list(CONFIGS)
    policies = {name: policy_for(model, name) for name in names}
    times: dict[str, list[float]] = {name: [] for name in names}
    for t, obs in enumerate(episode(args, args.warmup + args.steps)):
        for name in names[t % 3 :] + names[: t % 3]:
            tick = time.perf_counter()
            policies[name].step(obs)
            if t >= args.warmup:
                times[name].append((time.perf_counter() - tick) * 1e3)
    return {
        "parameters": sum(p.numel() for p in model.parameters()),
        "history_frames": {n: len(p.last_offsets) - 1 for n, p in policies.items()},
        "times_ms": times,
    }


def memory(args: argparse.Namespace, name: str) -> dict:
    model = build(args)
    policy = policy_for(model, name)
    after_build = rss_mb()
    for obs in episode(args, WINDOW // 2):
        policy.step(obs)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"peak_rss_mb": peak, "model_rss_mb": after_build}


def components(args: argparse.Namespace) -> dict:
    """Where a step's time goes: the vision tower at each resolution and the language model at
    the sequence lengths of the single-frame and the 5-history-frame prompts."""
    import torch

    model = build(args)
    cfg, dtype = model.config, model.dtype
    llm = model.vlm.language_model

    def median_ms(fn, repeats=5):
        fn()
        times = []
        for _ in range(repeats):
            tick = time.perf_counter()
            fn()
            times.append((time.perf_counter() - tick) * 1e3)
        return statistics.median(times)

    out = {}
    with torch.no_grad():
        for name, size in (
            ("vision_current", cfg.current_size),
            ("vision_history", cfg.history_size),
        ):
            pixels = torch.zeros(1, 3, *size, dtype=dtype)
            out[f"{name}_ms"] = median_ms(lambda pixels=pixels: model.encode_images(pixels))
        for name, history in (("llm_single", 0), ("llm_history5", 5)):
            length = len(model.processor.prompt_ids("put the bowl on the plate", history)) + 1
            embeds = torch.zeros(1, length, model.vlm.config.text_config.hidden_size, dtype=dtype)
            out[f"{name}_tokens"] = length
            out[f"{name}_ms"] = median_ms(lambda e=embeds: llm(inputs_embeds=e))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="internvl2.5-1b")
    parser.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    parser.add_argument("--views", default="agentview", help="current views, comma-separated")
    parser.add_argument("--warmup", type=int, default=6, help="steps before timing (fills k)")
    parser.add_argument("--steps", type=int, default=10, help="timed steps")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.worker:
        if args.worker == "latency":
            result = latency(args)
        elif args.worker == "components":
            result = components(args)
        else:
            result = memory(args, args.worker.removeprefix("memory:"))
        print(json.dumps(result))
        return

    def run(worker: str) -> dict:
        cmd = [sys.executable, __file__, "--worker", worker]
        for flag in ("preset", "dtype", "views", "warmup", "steps", "threads"):
            cmd += [f"--{flag}", str(getattr(args, flag))]
        print(f"running {worker} ...", file=sys.stderr, flush=True)
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    timing = run("latency")
    results = []
    for name in CONFIGS:
        times = timing["times_ms"][name]
        results.append(
            {
                "config": name,
                "history_frames": timing["history_frames"][name],
                "median_ms": statistics.median(times),
                "min_ms": min(times),
                "times_ms": times,
                **run(f"memory:{name}"),
            }
        )
    parts = run("components")

    base = results[0]
    print(
        f"\nFourDVLAPolicy.step, {args.preset} ({timing['parameters'] / 1e6:.0f} M params, "
        f"random init), {args.dtype}, CPU x{args.threads} threads, views {args.views}, "
        f"window {WINDOW}; median of {args.steps} steps after {args.warmup}"
    )
    header = f"{'config':<15} {'history':>7} {'ms/step':>9} {'x single':>9} {'peak MB':>9} "
    print(header + f"{'x single':>9} {'+MB over model':>15}")
    for r in results:
        r["latency_ratio"] = r["median_ms"] / base["median_ms"]
        r["memory_ratio"] = r["peak_rss_mb"] / base["peak_rss_mb"]
        print(
            f"{r['config']:<15} {r['history_frames']:>7} {r['median_ms']:>9.1f} "
            f"{r['latency_ratio']:>9.2f} {r['peak_rss_mb']:>9.0f} {r['memory_ratio']:>9.3f} "
            f"{r['peak_rss_mb'] - r['model_rss_mb']:>15.0f}"
        )
    uncached, cached = results[1], results[2]
    print(
        f"\ncached / single frame = {cached['latency_ratio']:.2f}x (goal <= 1.3x; the paper's "
        f"implementation: 160.0 / 76.5 = 2.09x); no cache / single frame = "
        f"{uncached['latency_ratio']:.2f}x; no cache / cached = "
        f"{uncached['median_ms'] / cached['median_ms']:.2f}x"
    )
    print(
        f"components: vision tower {parts['vision_current_ms']:.0f} ms at the current size, "
        f"{parts['vision_history_ms']:.0f} ms at the history size; language model "
        f"{parts['llm_single_ms']:.0f} ms for {parts['llm_single_tokens']} tokens (single frame), "
        f"{parts['llm_history5_ms']:.0f} ms for {parts['llm_history5_tokens']} (5 history frames)"
    )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        report = {"args": vars(args), "results": results, "components": parts}
        Path(args.out).write_text(json.dumps(report, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
