"""Per-step latency and peak memory of FourDVLAPolicy.step for every history sampler and action
head, side by side.

- single frame: k = 1, the current frame only (the MLP head);
- MBS, no cache: memory bank sampling over a window of 20, 5 history frames + current, every kept
  history frame re-encoded by the vision tower at every step;
- MBS, cached: the same, with each frame's history features computed once, when it arrives;
- uniform / grid / Q-Former / adaptive: the other samplers at the same n and k, cached
  (``docs/ablations.md``);
- autoregressive / diffusion head: single frame with the other heads (the paper's head table
  compares FPS at one frame: MLP 12.6, AR 0.6, diffusion 8.7), predicting one action, and
  each head again predicting a chunk of 8, as the closed-loop experiments' models do (the
  autoregressive head then decodes 7 x 8 tokens);
- the history budget options (``docs/ablations.md``), MBS cached: history features derived from
  the current encode (``history_from_current``, no 224 x 224 vision pass), 16 or 4 tokens a
  history frame (``history_pool`` 2 or 4), and both together.

All run on one random-init model (the InternVL2.5-1B architecture by default, bf16 where the
hardware has it and float32 on a CPU without bf16 units, CPU;
``--device cuda`` for a GPU) and the same synthetic calibrated RGB-D episode. Latency: the
policies take turns on each step in one process (rotating who goes first), so drift in the
machine's speed hits them alike.
Peak memory: each configuration again in its own process, so each peak is its own (resident
memory on CPU, allocated GPU memory on CUDA); that process then counts the floating-point
operations of one more step (torch's FlopCounterMode, attention through the math kernel). Also
times the components (vision tower per resolution, language model per prompt length,
preprocessing per view) and the ratio they imply on their own, a floor no caching can beat, and
measures how many leading prompt positions two consecutive steps share (the keys and values a
prefix cache could reuse). Prints a table and the ratios to single frame; writes JSON with
``--out``.

    python benchmarks/step_latency.py                      # InternVL2.5-1B, --dtype auto
    python benchmarks/step_latency.py --preset tiny --steps 4
    python benchmarks/step_latency.py --device cuda --out benchmarks/results/step_latency_gpu.json
    python benchmarks/step_latency.py --configs "single frame;MBS, cached;derived history"
    python benchmarks/step_latency.py --preset internvl2.5-4b --device cuda --fast-init \
        --configs "single frame;MBS, cached"          # as scripts/gpu_check.sh runs it
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import resource
import statistics
import subprocess
import sys
import time

import harness

# Name -> FourDVLAConfig changes over the built model (window 20, k = 6, MBS, MLP head), and
# whether the policy caches history features.
CONFIGS = {
    "single frame": ({"num_frames": 1}, True),
    "MBS, no cache": ({}, False),
    "MBS, cached": ({}, True),
    "uniform": ({"sampler": "uniform"}, True),
    "grid pooling": ({"sampler": "grid"}, True),
    "Q-Former": ({"sampler": "qformer"}, True),
    "adaptive": ({"sampler": "adaptive"}, True),
    "AR head": ({"num_frames": 1, "head": "autoregressive"}, True),
    "diffusion head": ({"num_frames": 1, "head": "diffusion"}, True),
    "MLP head, chunk 8": ({"num_frames": 1, "chunk": 8}, True),
    "AR head, chunk 8": ({"num_frames": 1, "head": "autoregressive", "chunk": 8}, True),
    "diffusion head, chunk 8": ({"num_frames": 1, "head": "diffusion", "chunk": 8}, True),
    "derived history": ({"history_from_current": True}, True),
    "16 tokens a frame": ({"history_pool": 2}, True),
    "4 tokens a frame": ({"history_pool": 4}, True),
    "derived + 16 tokens": ({"history_from_current": True, "history_pool": 2}, True),
    "derived + 4 tokens": ({"history_from_current": True, "history_pool": 4}, True),
}
# Named lists for --configs: the history budget options beside single frame and the paper's;
# the three heads predicting one action and a chunk of 8.
GROUPS = {
    "heads": [
        "single frame",
        "AR head",
        "diffusion head",
        "MLP head, chunk 8",
        "AR head, chunk 8",
        "diffusion head, chunk 8",
    ],
    "budget": [
        "single frame",
        "MBS, cached",
        "derived history",
        "16 tokens a frame",
        "4 tokens a frame",
        "derived + 16 tokens",
        "derived + 4 tokens",
    ],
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
    from transformers.initialization import no_init_weights

    from fourdvla.model import FourDVLA

    torch.set_num_threads(args.threads)
    with no_init_weights() if args.fast_init else contextlib.nullcontext():
        model = FourDVLA.from_preset(
            args.preset,
            dtype=getattr(torch, args.dtype),
            views=tuple(args.views.split(",")),
            window=WINDOW,
            num_frames=6,
        )
    model = model.to(args.device).eval()
    if args.fast_init:
        draw_weights(model)
    return model


def draw_weights(model) -> None:
    """Random weights drawn where the model is (--fast-init): normal(0, 0.02) matrices, norms'
    scales 1, every other vector 0. The timings do not depend on the values, and on a CPU the
    library's initialisation of the 4B takes minutes (a GPU draws them in a moment)."""
    import torch

    with torch.no_grad():
        for name, param in model.named_parameters():
            if param.ndim >= 2:
                param.normal_(0.0, 0.02)
            elif "norm" in name and name.endswith("weight"):
                param.fill_(1.0)
            else:
                param.zero_()


def counted_gflops(fn) -> float:
    """Floating-point operations of ``fn()`` in GFLOP, attention included by running it through
    the math kernel while counting (the fused kernels are opaque to the counter)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def synchronize(device: str) -> None:
    """Wait for queued GPU work, so the clock measures it (a step returns before the new frame's
    history encode has run on the GPU)."""
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def policy_for(model, name: str):
    """A policy of configuration ``name`` on ``model``'s weights (shared, not copied)."""
    from fourdvla.model import FourDVLA, FourDVLAProcessor
    from fourdvla.policy import FourDVLAPolicy

    changes, cache_history = CONFIGS[name]
    config = model.config.replace(**changes)
    if config != model.config:  # the new parts (a head, a compressor) start random, as timed
        processor = FourDVLAProcessor(config, model.processor.tokenizer)
        device = next(model.parameters()).device
        model = FourDVLA(config, model.vlm, processor).to(device).eval()
    return FourDVLAPolicy(model, cache_history=cache_history)


def episode(args: argparse.Namespace, steps: int):
    from fourdvla.synthetic import synthetic_episode

    return synthetic_episode(steps=steps, size=(240, 320), views=tuple(args.views.split(",")))


def latency(args: argparse.Namespace) -> dict:
    model = build(args)
    names = args.configs
    policies = {name: policy_for(model, name) for name in names}
    times: dict[str, list[float]] = {name: [] for name in names}
    for t, obs in enumerate(episode(args, args.warmup + args.steps)):
        first = t % len(names)
        for name in names[first:] + names[:first]:
            tick = time.perf_counter()
            policies[name].step(obs)
            synchronize(args.device)
            if t >= args.warmup:
                times[name].append((time.perf_counter() - tick) * 1e3)
    return {
        "parameters": sum(p.numel() for p in model.parameters()),
        "history_frames": {n: len(p.last_offsets) - 1 for n, p in policies.items()},
        "times_ms": times,
    }


def memory(args: argparse.Namespace, name: str) -> dict:
    """Peak memory of ``name`` and that of the model alone, in MB: resident set size on CPU,
    allocated device memory on CUDA; then the operations of one more step (``step_gflops``:
    everything the step runs, the new frame's history encode included)."""
    import torch

    gpu = args.device.startswith("cuda")
    model = build(args)
    policy = policy_for(model, name)
    after_build = torch.cuda.memory_allocated() / 2**20 if gpu else rss_mb()
    for obs in episode(args, WINDOW // 2):
        policy.step(obs)
    synchronize(args.device)
    if gpu:
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    last = episode(args, WINDOW // 2 + 1)[-1]
    return {
        "peak_mb": peak,
        "model_mb": after_build,
        "step_gflops": counted_gflops(lambda: policy.step(last)),
    }


def components(args: argparse.Namespace) -> dict:
    """Where a step's time goes: the vision tower at each resolution and the language model at
    the sequence lengths of the single-frame and the 5-history-frame prompts, in milliseconds and
    in floating-point operations (:func:`counted_gflops`); preprocessing of one view at each size
    in milliseconds; the attention kernels the backbone runs; and the prompt prefix two
    consecutive MBS steps share."""
    import torch

    model = build(args)
    cfg, dtype = model.config, model.dtype
    llm = model.vlm.language_model

    def median_ms(fn, repeats=5):
        fn()
        times = []
        for _ in range(repeats):
            synchronize(args.device)
            tick = time.perf_counter()
            fn()
            synchronize(args.device)
            times.append((time.perf_counter() - tick) * 1e3)
        return statistics.median(times)

    passes = {}
    for name, size in (("vision_current", cfg.current_size), ("vision_history", cfg.history_size)):
        pixels = torch.zeros(1, 3, *size, dtype=dtype, device=args.device)
        passes[name] = lambda pixels=pixels: model.encode_images(pixels)
    out = {}
    for name, history in (("llm_single", 0), ("llm_history5", 5)):
        length = len(model.processor.prompt_ids("put the bowl on the plate", history)) + 1
        width = model.vlm.config.text_config.hidden_size
        embeds = torch.zeros(1, length, width, dtype=dtype, device=args.device)
        out[f"{name}_tokens"] = length
        passes[name] = lambda e=embeds: llm(inputs_embeds=e)
    with torch.no_grad():
        for name, fn in passes.items():
            out[f"{name}_ms"] = median_ms(fn)
            out[f"{name}_gflops"] = counted_gflops(fn)
    # What a cached step must still do beyond a single-frame one: encode the new frame at the
    # history size, and run the language model over the longer prompt.
    for unit in ("ms", "gflops"):
        current, history, single, history5 = (out[f"{name}_{unit}"] for name in passes)
        out[f"floor_ratio_{unit}"] = (current + history + history5) / (current + single)

    camera = episode(args, 1)[0]["cameras"][cfg.views[0]]
    out.update(preprocessing_ms(model, camera, median_ms))
    out["attn_implementation"] = {
        "vision": model.vlm.config.vision_config._attn_implementation,
        "text": model.vlm.config.text_config._attn_implementation,
    }
    out.update(shared_prefix(args, model))
    return out


def preprocessing_ms(model, camera: dict, median_ms) -> dict:
    """Milliseconds to preprocess one camera at the current and at the history size: a step with
    history makes both for the primary view (``processor.frame_views``), so fusing them into one
    resize could save at most the second."""
    cfg, processor = model.config, model.processor
    return {
        "preprocess_current_ms": median_ms(lambda: processor.view(camera, cfg.current_size)),
        "preprocess_history_ms": median_ms(lambda: processor.view(camera, cfg.history_size)),
    }


def shared_prefix(args: argparse.Namespace, model) -> dict:
    """How many leading positions of the language model's input consecutive MBS cached steps
    share exactly, once the history is full: all that a key/value cache of an unchanged prompt
    prefix could skip (the current frame's tokens follow the first few and change every step).
    """
    policy = policy_for(model, "MBS, cached")
    seen = []
    hook = model.vlm.language_model.register_forward_pre_hook(
        lambda module, a, kwargs: seen.append(kwargs["inputs_embeds"][0].detach().clone()),
        with_kwargs=True,
    )
    for obs in episode(args, 9):
        policy.step(obs)
    hook.remove()
    shared = []
    for before, after in itertools.pairwise(seen[6:]):  # from the first full history on
        length = min(len(before), len(after))
        same = (before[:length] == after[:length]).all(dim=-1)
        shared.append(int(same.long().cumprod(0).sum()))
    return {"shared_prefix_tokens": min(shared), "shared_prefix_of": len(seen[-1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="internvl2.5-1b")
    parser.add_argument(
        "--dtype",
        default="auto",
        choices=["auto", "bfloat16", "float32"],
        help="auto: bfloat16 on a GPU or a CPU with bf16 units, float32 on a CPU that would "
        "emulate bf16 (up to ~90x slower there), so runs on both kinds of machine compare",
    )
    parser.add_argument("--views", default="agentview", help="current views, comma-separated")
    parser.add_argument("--warmup", type=int, default=6, help="steps before timing (fills k)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument(
        "--configs",
        default=";".join(CONFIGS),
        help=f"separated by ';', single frame first (default: all of {'; '.join(CONFIGS)}), or "
        f"the name of a group: {', '.join(GROUPS)}",
    )
    parser.add_argument(
        "--fast-init",
        action="store_true",
        help="skip the library's CPU initialisation and draw the weights on the device (the "
        "timings do not depend on them; the 4B's CPU init takes minutes)",
    )
    parser.add_argument("--out", help="write the results as JSON here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.dtype == "auto":  # resolved once, so every worker and the JSON name the same one
        from fourdvla.hardware import resolve_dtype

        args.dtype = str(resolve_dtype("auto", args.device)).removeprefix("torch.")
    args.configs = GROUPS.get(args.configs, args.configs.split(";"))
    unknown = [c for c in args.configs if c not in CONFIGS]
    if unknown or args.configs[0] != "single frame":
        parser.error(f"--configs: unknown {unknown}, or single frame not first")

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
        for flag in ("preset", "dtype", "views", "warmup", "steps", "threads", "device"):
            cmd += [f"--{flag}", str(getattr(args, flag))]
        cmd += ["--configs", ";".join(args.configs)] + ["--fast-init"] * args.fast_init
        print(f"running {worker} ...", file=sys.stderr, flush=True)
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    timing = run("latency")
    results = []
    for name in args.configs:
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
    where = args.device if args.device != "cpu" else f"CPU x{args.threads} threads"
    if args.device.startswith("cuda"):
        import torch

        where += f" ({torch.cuda.get_device_name(args.device)})"
    memory_kind = "GPU allocated" if args.device.startswith("cuda") else "peak RSS"
    print(
        f"\nFourDVLAPolicy.step, {args.preset} ({timing['parameters'] / 1e6:.0f} M params, "
        f"random init), {args.dtype}, {where}, views {args.views}, "
        f"window {WINDOW}; median of {args.steps} steps after {args.warmup}"
    )
    print(f"memory: {memory_kind}")
    header = f"{'config':<20} {'history':>7} {'ms/step':>9} {'steps/s':>8} {'x single':>9} "
    header += f"{'paired x':>9} {'GFLOP':>7} {'x ops':>6} "
    print(header + f"{'peak MB':>9} {'x single':>9} {'+MB over model':>15}")
    for r in results:
        r["latency_ratio"] = r["median_ms"] / base["median_ms"]
        # Step t of every configuration ran within seconds of the others: the median of the
        # per-step ratios is what drift in this machine's speed disturbs least.
        pairs = zip(r["times_ms"], base["times_ms"], strict=True)
        r["paired_ratio"] = statistics.median(mine / single for mine, single in pairs)
        r["memory_ratio"] = r["peak_mb"] / base["peak_mb"]
        r["steps_per_s"] = 1e3 / r["median_ms"]
        r["ops_ratio"] = r["step_gflops"] / base["step_gflops"]
        print(
            f"{r['config']:<20} {r['history_frames']:>7} {r['median_ms']:>9.1f} "
            f"{r['steps_per_s']:>8.2f} {r['latency_ratio']:>9.2f} {r['paired_ratio']:>9.2f} "
            f"{r['step_gflops']:>7.0f} {r['ops_ratio']:>6.2f} "
            f"{r['peak_mb']:>9.0f} {r['memory_ratio']:>9.3f} {r['peak_mb'] - r['model_mb']:>15.0f}"
        )
    by_name = {r["config"]: r for r in results}
    if {"MBS, no cache", "MBS, cached"} <= set(by_name):
        uncached, cached = by_name["MBS, no cache"], by_name["MBS, cached"]
        print(
            f"\ncached / single frame = {cached['latency_ratio']:.2f}x, paired per step "
            f"{cached['paired_ratio']:.2f}x (goal <= 1.3x; the paper's "
            f"implementation: 160.0 / 76.5 = 2.09x); no cache / single frame = "
            f"{uncached['latency_ratio']:.2f}x; no cache / cached = "
            f"{uncached['median_ms'] / cached['median_ms']:.2f}x"
        )
    budget = [r for r in results if r["config"] in GROUPS["budget"][2:]]
    if budget:
        best = min(budget, key=lambda r: r["paired_ratio"])
        print(
            f"history budget options: the fastest, {best['config']}, "
            f"{best['paired_ratio']:.2f}x single frame paired (goal <= 1.15x: "
            f"{'met' if best['paired_ratio'] <= 1.15 else 'not met'}), "
            f"{best['ops_ratio']:.2f}x in operations"
        )
    if "AR head" in by_name:
        print(
            f"MLP head / AR head steps per second = {by_name['AR head']['paired_ratio']:.1f}x"
            f" paired (the paper: 12.6 / 0.6 = 21x)"
            + (
                f"; MLP / diffusion = {by_name['diffusion head']['paired_ratio']:.2f}x slower for "
                f"diffusion (the paper: 12.6 / 8.7 = 1.45x)"
                if "diffusion head" in by_name
                else ""
            )
        )
    if {"MLP head, chunk 8", "AR head, chunk 8"} <= set(by_name):
        mlp = by_name["MLP head, chunk 8"]["times_ms"]
        for head in ("AR head, chunk 8", "diffusion head, chunk 8"):
            if head in by_name:
                pairs = zip(by_name[head]["times_ms"], mlp, strict=True)
                ratio = statistics.median(mine / theirs for mine, theirs in pairs)
                print(
                    f"predicting a chunk of 8: MLP head / {head.split(',')[0]} steps per "
                    f"second = {ratio:.1f}x paired"
                )
    print(
        f"components: vision tower {parts['vision_current_ms']:.0f} ms at the current size, "
        f"{parts['vision_history_ms']:.0f} ms at the history size; language model "
        f"{parts['llm_single_ms']:.0f} ms for {parts['llm_single_tokens']} tokens (single frame), "
        f"{parts['llm_history5_ms']:.0f} ms for {parts['llm_history5_tokens']} (5 history frames)"
    )
    ops = [parts[f"{name}_gflops"] for name in ("vision_current", "vision_history")]
    ops += [parts[f"{name}_gflops"] for name in ("llm_single", "llm_history5")]
    print(
        f"floor from the components, (current + history encode + longer prompt) / (current + "
        f"short prompt): {parts['floor_ratio_ms']:.2f}x in time; {parts['floor_ratio_gflops']:.2f}x"
        f" in operations, ({ops[0]:.4g} + {ops[1]:.4g} + {ops[3]:.4g}) / ({ops[0]:.4g} + "
        f"{ops[2]:.4g}) GFLOP"
    )
    print(
        f"preprocessing one view: {parts['preprocess_current_ms']:.1f} ms at the current size, "
        f"{parts['preprocess_history_ms']:.1f} ms at the history size; "
        f"attention: {parts['attn_implementation']}; consecutive MBS steps share the first "
        f"{parts['shared_prefix_tokens']} of {parts['shared_prefix_of']} language-model inputs"
    )
    harness.write(args.out, args, results, memory=memory_kind, components=parts)


if __name__ == "__main__":
    main()
