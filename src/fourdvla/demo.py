"""``fourdvla demo``: the whole loop on one CPU box, from scripted demonstrations to closed-loop
success.

1. Record scripted-expert demonstrations of one libero_spatial task (RGB-D + calibration) into an
   episode store (reused when already there).
2. Train the tiny 4D-VLA with the ``demo-cpu`` recipe.
3. Evaluate it closed loop on held-out init states.
4. Write a report folder: ``results.json``, ``loss.png``, ``success.md`` and one rollout video.

Every stage resumes: the store skips recorded episodes, training continues from its latest
checkpoint, the evaluation skips finished episodes. A quick run has its own default folder
(``outputs/demo-quick``), and a run folder trained with another recipe, or an evaluation folder
with another checkpoint or settings, is refused rather than reused.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from fourdvla.data.libero import RecordJob, record_all
from fourdvla.data.store import EpisodeStore
from fourdvla.eval import EvalSettings, evaluate_libero
from fourdvla.policy import check_execute
from fourdvla.train import get_recipe, train
from fourdvla.train.trainer import check_recipe, latest_checkpoint


@dataclass(frozen=True)
class DemoSettings:
    """What the demo runs. ``quick`` shrinks everything to a smoke run of a few minutes."""

    out: str = "outputs/demo"
    task: int = 0
    train_states: tuple[int, ...] = tuple(range(40))
    test_states: tuple[int, ...] = tuple(range(40, 50))
    size: int = 128
    workers: int = 2
    spatial: bool = True
    train_overrides: tuple[str, ...] = ()
    max_eval_steps: int = 0
    execute: int = 4  # actions of each predicted chunk run open loop (1..the recipe's chunk)

    @classmethod
    def quick(cls, **changes) -> DemoSettings:
        base = cls(
            out="outputs/demo-quick",  # not the full run's: its stages would reuse these
            train_states=tuple(range(3)),
            test_states=(40,),
            max_eval_steps=40,
            train_overrides=("max_steps=20", "batch_size=8", "checkpoint_every=10"),
        )
        return base if not changes else cls(**{**asdict(base), **changes})


def loss_plot(metrics: Path, path: Path) -> None:
    import matplotlib  # the sim and train extras

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("loss", "translation", "rotation", "gripper"):
        ax.plot([r["step"] for r in rows], [r[key] for r in rows], label=key)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss (normalised actions)")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("demo-cpu training loss")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _check_recordings(store: Path, size: int) -> None:
    """Refuse recordings of another image size: the record stage would keep them by name."""
    if not (store / "store.json").exists():
        return
    sizes = {tuple(s) for e in EpisodeStore(store).index.values() for s in e["cameras"].values()}
    if sizes - {(size, size)}:
        raise ValueError(
            f"out: {store} holds recordings at {sorted(sizes)} (height, width), not "
            f"{size} x {size}; use another --out"
        )


def run_demo(settings: DemoSettings, progress: bool = True) -> dict:
    overrides = [*settings.train_overrides, f"model.spatial={str(settings.spatial).lower()}"]
    recipe = get_recipe("demo-cpu").override(overrides)
    check_execute(settings.execute, recipe.model_config().chunk)  # before recording or training
    out = Path(settings.out)
    run = out / ("run" if settings.spatial else "run_no_spatial")
    check_recipe(run, recipe)  # before recording: a refused run should cost nothing
    _check_recordings(out / "episodes", settings.size)

    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    timings = {}

    tick = time.perf_counter()
    store = out / "episodes"
    jobs = [
        RecordJob(
            "libero_spatial",
            settings.task,
            i,
            str(store),
            cameras=recipe.model_config().views,
            height=settings.size,
            width=settings.size,
        )
        for i in settings.train_states
    ]
    recorded = record_all(jobs, workers=settings.workers, progress=progress)
    failed = [r for r in recorded if r["status"] == "failed"]
    if failed:
        raise RuntimeError(f"recording failed: {failed[0]}")
    timings["record_s"] = time.perf_counter() - tick

    tick = time.perf_counter()
    if not (run / "model" / "model.safetensors").exists():
        train(recipe, store, run, resume=latest_checkpoint(run) is not None, progress=progress)
    timings["train_s"] = time.perf_counter() - tick

    tick = time.perf_counter()
    evaluation = out / ("eval" if settings.spatial else "eval_no_spatial")
    info = evaluate_libero(
        EvalSettings(
            run / "model",
            evaluation,
            height=settings.size,
            width=settings.size,
            hard_reset=False,
            max_steps=settings.max_eval_steps,
            execute=settings.execute,
        ),
        suite="libero_spatial",
        tasks=[settings.task],
        init_states=settings.test_states,
        seeds=(0,),
        workers=settings.workers,
        progress=progress,
    )
    timings["eval_s"] = time.perf_counter() - tick
    if not info["overall"]["complete"]:
        raise RuntimeError(
            f"evaluation incomplete: {info['overall']['n_missing']} episodes did not run "
            f"({'; '.join(info['overall']['worker_errors']) or 'no error reported'}); "
            "run the demo again to finish them"
        )

    suffix = "" if settings.spatial else "_no_spatial"
    loss_plot(run / "metrics.jsonl", report / f"loss{suffix}.png")
    videos = info["overall"]["video_paths"]
    if videos:
        shutil.copy(videos[0], report / f"rollout{suffix}.mp4")
    episodes = info["per_episode"]
    lines = ["| init state | success | steps |", "|---|---|---|"]
    lines += [
        f"| {e['init_state']} | {'yes' if e['success'] else 'no'} | {e['steps']} |"
        for e in episodes
    ]
    lines.append(f"| **all {len(episodes)}** | **{info['overall']['pc_success']:.0f}%** | |")
    (report / f"success{suffix}.md").write_text("\n".join(lines) + "\n")
    results = {
        "settings": asdict(settings),
        "recipe": recipe.to_dict(),
        "demonstrations": len(settings.train_states),
        "demonstration_successes": sum(r.get("success", False) for r in recorded),
        "held_out_init_states": list(settings.test_states),
        "pc_success": info["overall"]["pc_success"],
        "successes": sum(e["success"] for e in episodes),
        "episodes": len(episodes),
        "timings_s": timings,
        "total_s": sum(timings.values()),
        "eval_info": str((evaluation / "eval_info.json").relative_to(out)),  # the run folder's
    }
    (report / f"results{suffix}.json").write_text(json.dumps(results, indent=2))
    return results
