"""``fourdvla experiment pretrain``: cross-scene 4D pretraining, then fine-tuning (the paper's
title claim: its Fig. 1 argument and the pretraining rows of its 3D ablation table).

The argument: pooled data from many scenes, cameras and robot frames gives an RGB model a
dispersed conditional action distribution, since from pixels alone it cannot tell in which
frame an action is expressed; 3D points in each sample's robot frame make the distribution
consistent, so pretraining on such a pool helps the 3D model and not the RGB one.

At CPU scale: the corpus is scripted-expert trajectories of 19 LIBERO tasks (libero_spatial 1-9
and libero_object 0-9; the target, libero_spatial task 0, is left out), each rendered from a few
viewpoints drawn at random around its scene (``RandomViews``), each (trajectory, view) pair in a
robot frame of its own (coordinate-system chaos, as DROID's many set-ups), so that RGB alone
cannot tell the frame. Two models are pretrained on it per seed, RGB and RGB-D with spatial
tokens; each, and the same architecture from scratch, is fine-tuned on the MV-Bench target (its
six training views, no chaos) and tested closed loop in-view, at small offsets from the training
views (5 and 10 degrees) and cross-view (15 and 30 degrees): four arms, a curve over the offset.

Outputs: one JSON per run in the results folder (pretraining runs with their loss curves,
fine-tuned runs with their success per view and per-episode records), then ``summary.json``,
``table.md``, ``dose_response.png`` and ``pretraining_loss.png`` (``pretrain_report``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fourdvla.data.libero import RecordJob
from fourdvla.experiments.common import (
    ARMS,
    PRIMARY,
    Evaluation,
    Recording,
    Run,
    Training,
    claimed,
    record,
    seeds_to_run,
    store_of,
    train_and_test,
    train_run,
    training_facts,
)
from fourdvla.experiments.pretrain_report import INITS, pilot_plot, report, summarise
from fourdvla.experiments.registry import Experiment, register
from fourdvla.experiments.results import ResultsFolder
from fourdvla.jobs import LOCAL, Backend
from fourdvla.sim.cameras import TEST_AZIMUTHS, RandomViews, view_name
from fourdvla.train import get_recipe

CORPUS_TASKS = (
    *(("libero_spatial", task) for task in range(1, 10)),
    *(("libero_object", task) for task in range(10)),
)


@dataclass(frozen=True)
class Corpus:
    """The pretraining trajectories: the expert on ``tasks`` from ``init_states``, each
    rendered at ``size`` x ``size`` from ``views`` drawn for it around its scene, in the render
    mode ``antialias`` / ``reflections`` (the fast mode: neither)."""

    tasks: tuple[tuple[str, int], ...] = CORPUS_TASKS
    init_states: tuple[int, ...] = tuple(range(10))
    views: RandomViews = field(default_factory=RandomViews)
    size: int = 128
    antialias: bool = False
    reflections: bool = False

    def jobs(self, store: Path) -> list[RecordJob]:
        return [
            RecordJob(
                suite,
                task,
                state,
                str(store),
                cameras=(),
                height=self.size,
                width=self.size,
                antialias=self.antialias,
                reflections=self.reflections,
                views=self.views,
            )
            for suite, task in self.tasks
            for state in self.init_states
        ]


@dataclass(frozen=True)
class Pretraining:
    """How both models are pretrained: the ``demo-cpu`` recipe on ``preset`` for ``steps`` of
    ``batch_size``, each sample's primary view one of its episode's drawn views, each (episode,
    view) pair's robot frame turned about z by up to ``rotation_deg`` and moved by up to
    ``translation_m`` per axis (``fourdvla.data.chaos``)."""

    steps: int = 3000
    batch_size: int = 32
    checkpoint_every: int = 500
    rotation_deg: float = 180.0
    translation_m: float = 0.5
    preset: str = "tiny"

    def recipe(self, corpus: Corpus, arm: str, seed: int, steps: int | None = None):
        return get_recipe("demo-cpu").override(
            [
                f"preset={self.preset}",
                f"model.views={PRIMARY}",
                f"model.spatial={str(ARMS[arm]).lower()}",
                "view_pool=" + ",".join(corpus.views.names()),
                f"chaos_rotation_deg={self.rotation_deg}",
                f"chaos_translation_m={self.translation_m}",
                f"seed={seed}",
                f"max_steps={steps or self.steps}",
                f"batch_size={self.batch_size}",
                f"checkpoint_every={self.checkpoint_every}",
            ]
        )


def _fast_target() -> Recording:
    return Recording(antialias=False, reflections=False)


@dataclass(frozen=True)
class PretrainProtocol:
    """The experiment, fixed before it runs: the corpus and its pretraining; the target's
    recording (MV-Bench's: libero_spatial task 0 from its six training views, in the fast
    render mode), fine-tuned from the first ``demos`` of its trajectories with ``finetune``;
    the test from the training views, the ``dose_views`` (5 and 10 degrees from a training view)
    and the ``cross_views`` (MV-Bench's test views, 15 and 30 degrees); the seeds. Every seed
    pretrains its own two models; the arms of a seed share their initial weights. Fine-tuning
    from 10 demonstrations as well as 40 doubles the fine-tuning and the test, past the budget
    of about 10 CPU-hours (docs/results.md), so ``demos`` is 40 alone."""

    corpus: Corpus = field(default_factory=Corpus)
    pretraining: Pretraining = field(default_factory=Pretraining)
    target: Recording = field(default_factory=_fast_target)
    demos: tuple[int, ...] = (40,)
    finetune: Training = field(default_factory=Training)
    evaluation: Evaluation = field(default_factory=Evaluation)
    dose_views: tuple[int, ...] = (5, 65, 125, 10, 70, 130)
    cross_views: tuple[int, ...] = tuple(TEST_AZIMUTHS)
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)

    def __post_init__(self):
        if any(not 1 <= n <= len(self.target.init_states) for n in self.demos):
            raise ValueError(f"demos: each in 1..{len(self.target.init_states)}")
        if self.target.antialias != self.corpus.antialias or (
            self.target.reflections != self.corpus.reflections
        ):
            raise ValueError("target: must render as the corpus does")

    @classmethod
    def quick(cls) -> PretrainProtocol:
        """A smoke run of a few minutes: two trajectories of two tasks from two views, a few
        steps of each training, one short episode from one view of each kind, one seed."""
        return cls(
            corpus=Corpus(
                tasks=(("libero_spatial", 1), ("libero_object", 0)),
                init_states=(0,),
                views=RandomViews(count=2),
            ),
            pretraining=Pretraining(steps=4, batch_size=8, checkpoint_every=2),
            target=Recording(
                init_states=(0, 1),
                pool=(0, 60),
                views_per_trajectory=1,
                antialias=False,
                reflections=False,
            ),
            demos=(2,),
            finetune=Training(steps=4, batch_size=8, checkpoint_every=2),
            evaluation=Evaluation(init_states=(40,), max_steps=8),
            dose_views=(5,),
            cross_views=(30,),
            seeds=(0,),
        )

    def recording(self, demos: int) -> Recording:
        """The target's recording from its first ``demos`` trajectories."""
        return replace(self.target, init_states=self.target.init_states[:demos])

    @property
    def views(self) -> tuple[int, ...]:
        return (*self.target.pool, *self.dose_views, *self.cross_views)

    def offset(self, azimuth: int) -> int:
        """Degrees from ``azimuth`` to the nearest training view."""
        return min(
            min(abs(azimuth - a) % 360, 360 - abs(azimuth - a) % 360) for a in self.target.pool
        )

    def view_groups(self) -> dict[int, tuple[str, ...]]:
        """The evaluated views (camera names) by their offset from the training views (0:
        in-view)."""
        groups: dict[int, list[str]] = {}
        for azimuth in self.views:
            groups.setdefault(self.offset(azimuth), []).append(view_name(azimuth))
        return {offset: tuple(names) for offset, names in sorted(groups.items())}

    @staticmethod
    def pretrain_name(arm: str, seed: int) -> str:
        return f"pretrain-{arm}_seed{seed}"

    @staticmethod
    def run_name(init: str, arm: str, demos: int, seed: int) -> str:
        return f"{init}-{arm}_demos{demos}_seed{seed}"

    def finetune_recipe(self, arm: str, seed: int, init_from: str = ""):
        """The fine-tuning recipe of an arm: the spatial experiments' training on the target,
        on the pretraining's architecture, from ``init_from`` (a pretrained model) or scratch."""
        recipe = self.finetune.recipe(self.target, arm, seed)
        changes = [f"preset={self.pretraining.preset}"]
        return recipe.override([*changes, *([f"init_from={init_from}"] if init_from else [])])


def run_pretrain(
    protocol: PretrainProtocol,
    out: str | Path,
    results: str | Path,
    workers: int = 2,
    progress: bool = True,
    ablate: bool = False,
    seeds: tuple[int, ...] | None = None,
    backend: Backend = LOCAL,
) -> dict:
    """Run what ``results`` lacks: for each number of demonstrations, seed by seed, the two
    pretraining runs, then the four fine-tuned arms, each evaluated; then summarise. ``ablate``
    is not used (the arms are the ablation). Recording and evaluation run over ``workers`` of
    ``backend``."""
    out, folder = Path(out), ResultsFolder(results, protocol, "pretrain")
    pool = (workers, progress, backend)
    for demos in protocol.demos:
        for seed in seeds_to_run(protocol, seeds):
            for arm in ARMS:
                pretrain_run(protocol, folder, out, arm, seed, *pool)
            for init in INITS:
                for arm in ARMS:
                    finetune_run(protocol, folder, out, init, arm, demos, seed, *pool)
                    summarise(protocol, folder)
    return summarise(protocol, folder)


def pretrain_run(
    protocol,
    folder,
    out: Path,
    arm: str,
    seed: int,
    workers,
    progress,
    backend=LOCAL,
    weights: bool = False,
) -> Path:
    """Pretrain one model on the corpus (recorded once), unless its results are in; returns
    its run folder. With ``weights`` (a fine-tuning starts from it), the model must be on this
    machine with the recorded weights' sha256: one missing (results are committed, checkpoints
    are not) is pretrained again, and other bits raise, this time and every time after, so a
    fine-tuned arm starts from the very model its pretraining results describe."""
    name = protocol.pretrain_name(arm, seed)
    run_dir = out / "runs" / name
    with claimed(out, name, wait=True):  # a fine-tuning waits for the pretraining it starts from
        done = folder.load(name)
        if done is not None and not weights:
            return run_dir
        if done is None or not (run_dir / "model" / "model.safetensors").exists():
            store = store_of(out, protocol.corpus)
            record(protocol.corpus, store, workers, progress, backend)
            recipe = protocol.pretraining.recipe(protocol.corpus, arm, seed)
            train_s = train_run(recipe, store, run_dir, progress)
        facts = training_facts(run_dir)
        if done is None:
            run = {"arm": arm, "seed": seed, "stage": "pretraining", "train_s": train_s}
            folder.save(name, run | facts)
        elif facts["weights_sha256"] != done["weights_sha256"]:
            raise RuntimeError(
                f"{name}: the model here, pretrained again, has weights' sha256 "
                f"{facts['weights_sha256']}, not the recorded {done['weights_sha256']} (another "
                f"CPU or library version computes other bits); {run_dir / 'model'} is a "
                f"different model, so its fine-tuned arms would not start from the pretraining "
                f"their results name: run on a machine like its 'training_machine', or move "
                f"{folder.path(name)} aside with the fine-tuned arms that started from it and "
                f"run them all again"
            )
    return run_dir


def finetune_run(
    protocol, folder, out: Path, init, arm, demos, seed, workers, progress, backend=LOCAL
) -> None:
    """Fine-tune one arm on the target's first ``demos`` trajectories and evaluate it, unless
    its results are in."""
    name = protocol.run_name(init, arm, demos, seed)
    with claimed(out, name) as ours:
        if ours and folder.load(name) is None:  # not finished by another process meanwhile
            recording = protocol.recording(demos)
            store = store_of(out, recording)
            record(recording, store, workers, progress, backend)
            source = ""
            if init == "pretrained":
                pretrained = pretrain_run(
                    protocol, folder, out, arm, seed, workers, progress, backend, weights=True
                )
                source = str(pretrained / "model")
            facts = {"init": init, "arm": arm, "demos": demos, "seed": seed}
            recipe = protocol.finetune_recipe(arm, seed, source)
            run = Run(name, recipe, protocol.views, facts, train_dir=name, eval_dir=name)
            pool = (workers, progress, backend)
            train_and_test(run, folder, store, recording, protocol.evaluation, out, *pool)


PILOT_SEED = 100  # not a protocol seed: the pilot sets the protocol's pretraining length and size


@dataclass(frozen=True)
class PilotProtocol:
    """``fourdvla experiment pretrain-pilot``: the corpus pretrained at ``seed`` with each
    (preset, arm, steps) of ``runs``, to read the protocol's pretraining length and model size
    off their loss curves before any protocol run (the larger preset, about 4x the step time,
    for fewer steps: its loss against tiny's at equal steps says whether tiny is too small)."""

    corpus: Corpus = field(default_factory=Corpus)
    pretraining: Pretraining = field(default_factory=lambda: Pretraining(checkpoint_every=1000))
    runs: tuple[tuple[str, str, int], ...] = (
        ("tiny", "rgb", 4000),
        ("tiny", "3d", 4000),
        ("small", "3d", 2000),
    )
    seed: int = PILOT_SEED
    seeds: tuple[int, ...] = (PILOT_SEED,)

    @classmethod
    def quick(cls) -> PilotProtocol:
        quick = PretrainProtocol.quick()
        return cls(corpus=quick.corpus, pretraining=quick.pretraining, runs=(("tiny", "3d", 4),))


def run_pilot(
    protocol: PilotProtocol,
    out: str | Path,
    results: str | Path,
    workers: int = 2,
    progress: bool = True,
    ablate: bool = False,
    seeds: tuple[int, ...] | None = None,
    backend: Backend = LOCAL,
) -> dict:
    """Pretrain each pilot run (resumable); then ``report``. ``ablate`` and ``seeds`` are not
    used (one seed, no ablation)."""
    out, folder = Path(out), ResultsFolder(results, protocol, "pretrain-pilot")
    for preset, arm, steps in protocol.runs:
        name = f"{preset}-{arm}_seed{protocol.seed}"
        if folder.load(name) is not None:
            continue
        store = store_of(out, protocol.corpus)
        record(protocol.corpus, store, workers, progress, backend)
        pretraining = replace(protocol.pretraining, preset=preset, steps=steps)
        recipe = pretraining.recipe(protocol.corpus, arm, protocol.seed)
        run_dir = out / "pilot" / name
        train_s = train_run(recipe, store, run_dir, progress)
        facts = {"preset": preset, "arm": arm, "seed": protocol.seed, "train_s": train_s}
        folder.save(name, facts | training_facts(run_dir))
    return pilot_report(protocol, results)


def pilot_report(protocol: PilotProtocol, results: str | Path) -> dict:
    """``pilot_loss.png`` and ``table.md`` (each run's loss at every 1000th step) from the
    finished pilot runs."""
    folder = ResultsFolder(results, protocol, "pretrain-pilot")
    runs = {f"{p}-{a}": folder.load(f"{p}-{a}_seed{protocol.seed}") for p, a, _ in protocol.runs}
    curves = {name: run["losses"] for name, run in runs.items() if run is not None}
    folder.root.mkdir(parents=True, exist_ok=True)
    pilot_plot(curves, folder.root / "pilot_loss.png")
    (folder.root / "table.md").write_text(pilot_table(curves))
    return {
        "complete": len(curves) == len(protocol.runs),
        "final_loss": {name: curve["loss"][-1] for name, curve in curves.items()},
    }


def pilot_table(curves: dict[str, dict]) -> str:
    """Each pilot run's loss, the mean of the logged steps of the hundred up to every 1000th
    ("-" past the run's last step)."""
    marks = sorted({s for c in curves.values() for s in c["step"] if s % 1000 == 0})
    lines = [
        "| run | " + " | ".join(f"step {m}" for m in marks) + " |",
        "|---" * (len(marks) + 1) + "|",
    ]
    for name, curve in curves.items():
        step, loss = np.array(curve["step"]), np.array(curve["loss"])
        windows = [(step > m - 100) & (step <= m) for m in marks]
        # A run shorter than another has no steps at the later marks.
        cells = [f"{loss[w].mean():.3f}" if w.any() else "-" for w in windows]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


register(
    Experiment(
        "pretrain",
        "cross-scene 4D pretraining, then fine-tuning: four arms, in-view to cross-view",
        PretrainProtocol,
        PretrainProtocol.quick,
        run_pretrain,
        report,
        recordings="pretrain",
        queue=30,
    )
)
register(
    Experiment(
        "pretrain-pilot",
        "the pretraining pilot: loss curves that set the protocol's length and model size",
        PilotProtocol,
        PilotProtocol.quick,
        run_pilot,
        pilot_report,
        recordings="pretrain",
    )
)
