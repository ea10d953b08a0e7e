"""Success rate of the scripted expert over every init state of a LIBERO suite's tasks.

Runs the expert without rendering (physics only), with the evaluation protocol of
``fourdvla.sim.LiberoEnv``: reset to the init state (seed ``--seed`` before every reset), 10 wait
steps, then the expert until success or the suite's step limit. Prints a per-task table and
writes JSON.

    python benchmarks/expert_success.py --suite libero_spatial --workers 2 \
        --out benchmarks/results/expert_success_libero_spatial.json
"""

from __future__ import annotations

import multiprocessing as mp
import time

import harness

from fourdvla.sim import LiberoEnv
from fourdvla.sim.expert import expert_for_task


def run_task(args: tuple) -> dict:
    suite, task, states, seed = args
    env = LiberoEnv(suite, task, cameras=(), hard_reset=False)
    episodes = []
    for k in states:
        env.reset(k, seed=seed, render=False)
        expert = expert_for_task(suite, task, env.raw)
        expert.reset(env.raw)
        success = False
        while not success and env.steps < env.max_steps:
            _, success, _ = env.step(env.from_libero_action(expert.act(env.raw)), render=False)
        episodes.append({"init_state": k, "success": bool(success), "steps": env.steps})
    env.close()
    return {"task": task, "instruction": env.instruction, "episodes": episodes}


def main() -> None:
    parser = harness.parser(__doc__)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--tasks", default="0-9")
    parser.add_argument("--states", default="0-49")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    from fourdvla.cli.args import parse_indices

    tasks, states = parse_indices(args.tasks), parse_indices(args.states)
    tick = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(
            run_task, [(args.suite, t, states, args.seed) for t in tasks], chunksize=1
        )
    elapsed = time.perf_counter() - tick

    print(f"\nscripted expert on {args.suite}, init states {args.states}, seed {args.seed}")
    print(f"{'task':>4} {'success':>9} {'mean steps':>10}  failed init states   instruction")
    total = 0
    for r in results:
        wins = [e for e in r["episodes"] if e["success"]]
        failed = [e["init_state"] for e in r["episodes"] if not e["success"]]
        mean = sum(e["steps"] for e in wins) / max(len(wins), 1)
        r["successes"], r["pc_success"] = len(wins), 100 * len(wins) / len(r["episodes"])
        total += len(wins)
        print(
            f"{r['task']:>4} {len(wins):>4}/{len(r['episodes']):<4} {mean:>10.1f}  "
            f"{failed!s:<20} {r['instruction']}"
        )
    n = sum(len(r["episodes"]) for r in results)
    print(
        f"all  {total}/{n} = {100 * total / n:.1f}%; lowest task "
        f"{min(r['pc_success'] for r in results):.0f}%; {elapsed:.0f} s"
    )
    harness.write(args.out, args, results, successes=total, episodes=n, elapsed_s=elapsed)


if __name__ == "__main__":
    main()
