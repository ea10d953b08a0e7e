"""What the spatial experiments share: the recordings, the two model arms, training and
evaluating one run, the results files and their statistics.

Both experiments train the tiny model on scripted-expert trajectories of one libero_spatial task
seen from the MV-Bench rig's training views, each trajectory rendered from a few of those views
(rendering with software GL is the cost; a sample needs one view), and evaluate closed loop from
rig views on held-out init states. Every stage resumes: the store keeps recorded episodes, a
training run continues from its checkpoint, an evaluation skips finished episodes, and a run
whose results file exists is not run again. Results files are small JSON, one per run, meant to
be committed as they land so an experiment can finish on another machine.
"""

from __future__ import annotations

import fcntl
import json
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

from fourdvla.data.libero import RecordJob, record_all, recorded_otherwise
from fourdvla.data.store import EpisodeStore
from fourdvla.durable import write_atomic
from fourdvla.eval import EvalSettings, evaluate_libero, evaluate_mvbench
from fourdvla.eval.runner import checkpoint_hash
from fourdvla.experiments.results import ADDED, ResultsFolder, protocol_id
from fourdvla.jobs import LOCAL, Backend
from fourdvla.model import FourDVLA
from fourdvla.sim.cameras import TRAIN_AZIMUTHS, view_name
from fourdvla.train import Recipe, get_recipe, train
from fourdvla.train.trainer import MACHINE_FILE, check_recipe, latest_checkpoint

SUITE = "libero_spatial"
ARMS = {"rgb": False, "3d": True}  # arm -> spatial embedding (both read the same RGB-D data)
PRIMARY = "rig"  # the model's primary view: fed from a rig camera in training and evaluation


@dataclass(frozen=True)
class Recording:
    """The training trajectories: expert rollouts of ``task`` from ``init_states``, each
    rendered at ``size`` x ``size`` from ``views_per_trajectory`` of the ``pool`` azimuths
    (trajectory i from every ``len(pool) // views_per_trajectory``-th view starting at i, so each
    view sees the same number of trajectories). ``antialias`` and ``reflections`` are the render
    mode (``LiberoEnv``; the committed experiments ran without multisampling, with
    reflections), used for the evaluations too."""

    task: int = 0
    init_states: tuple[int, ...] = tuple(range(40))
    pool: tuple[int, ...] = TRAIN_AZIMUTHS
    views_per_trajectory: int = 3
    size: int = 128
    antialias: bool = False
    reflections: bool = field(default=True, metadata=ADDED)

    def __post_init__(self):
        if not 1 <= self.views_per_trajectory <= len(self.pool):
            raise ValueError(f"views_per_trajectory: must be in 1..{len(self.pool)}")
        if len(self.pool) % self.views_per_trajectory:
            raise ValueError("views_per_trajectory: must divide the pool's size")

    @property
    def tasks(self) -> tuple[int, ...]:
        return (self.task,)

    def views(self, trajectory: int) -> tuple[int, ...]:
        step = len(self.pool) // self.views_per_trajectory
        return self.pool[trajectory % step :: step]

    def jobs(self, store: Path) -> list[RecordJob]:
        return [
            RecordJob(
                SUITE,
                self.task,
                state,
                str(store),
                cameras=(),
                rig=self.views(i),
                height=self.size,
                width=self.size,
                antialias=self.antialias,
                reflections=self.reflections,
            )
            for i, state in enumerate(self.init_states)
        ]


@dataclass(frozen=True)
class Training:
    """How each arm is trained: the ``demo-cpu`` recipe on one view, the primary view fed from
    the pool, for ``steps`` optimizer steps of ``batch_size``."""

    steps: int = 1000
    batch_size: int = 32
    checkpoint_every: int = 200

    def recipe(self, recording: Recording, arm: str, seed: int, chaos_deg=0.0, chaos_m=0.0):
        return get_recipe("demo-cpu").override(
            [
                f"model.views={PRIMARY}",
                f"model.spatial={str(ARMS[arm]).lower()}",
                "view_pool=" + ",".join(view_name(a) for a in recording.pool),
                f"chaos_rotation_deg={chaos_deg}",
                f"chaos_translation_m={chaos_m}",
                f"seed={seed}",
                f"max_steps={self.steps}",
                f"batch_size={self.batch_size}",
                f"checkpoint_every={self.checkpoint_every}",
            ]
        )


@dataclass(frozen=True)
class Evaluation:
    """Closed loop from rig views, no chaos: ``init_states`` (held out from the recording) from
    each view, sim seed 0, the suite's step limit unless ``max_steps``, ``execute`` actions of
    each predicted chunk between predictions."""

    init_states: tuple[int, ...] = (40, 41, 42)
    max_steps: int = 0
    execute: int = 4


@dataclass(frozen=True)
class Protocol:
    """What both experiments fix before they run: the data, the training, the test, the arms
    and the training seeds."""

    recording: Recording = field(default_factory=Recording)
    training: Training = field(default_factory=Training)
    evaluation: Evaluation = field(default_factory=Evaluation)
    arms: tuple[str, ...] = tuple(ARMS)
    seeds: tuple[int, ...] = (0, 1, 2)


# The smoke runs' share: two trajectories from two views, a few training steps, one short
# episode per view, one seed.
QUICK = {
    "recording": Recording(init_states=(0, 1), pool=(0, 60), views_per_trajectory=1),
    "training": Training(steps=4, batch_size=8, checkpoint_every=2),
    "evaluation": Evaluation(init_states=(40,), max_steps=8),
    "seeds": (0,),
}


def seeds_to_run(protocol: Protocol, seeds: tuple[int, ...] | None) -> tuple[int, ...]:
    """The protocol's seeds to run now: all of them, or the chosen ones (``--seeds``), so a
    session can finish one seed of every arm and level before starting the next."""
    if seeds is None:
        return protocol.seeds
    unknown = sorted(set(seeds) - set(protocol.seeds))
    if unknown:
        raise ValueError(f"seeds: {unknown} are not in the protocol's seeds {protocol.seeds}")
    return tuple(s for s in protocol.seeds if s in seeds)


ABLATED = "3d-ablated"  # the 3d arm's models tested without their spatial embedding


def without_spatial_embedding(model: Path) -> Path:
    """A copy of a checkpoint with its spatial embedding removed (the test-time ablation)."""
    path = model.parent / "model_no_spatial"
    if not (path / "model.safetensors").exists():
        FourDVLA.from_pretrained(model, spatial=False).save_pretrained(path)
    return path


@dataclass(frozen=True)
class Run:
    """One model of an experiment: trained with ``recipe`` in ``out/runs/<train_dir>``, evaluated
    in ``out/eval/<eval_dir>`` from ``azimuths`` (rig views), or, when None, from the model's
    own LIBERO cameras on every task of the recording; ``facts`` go into its results file.

    A run may have an ``ablated`` results name and arm: the same model tested after ``ablate``
    turned its checkpoint into one without an input (the spatial embedding, the history): does
    the model use that input at all?"""

    name: str
    recipe: Recipe
    azimuths: tuple[int, ...] | None
    facts: dict
    train_dir: str
    eval_dir: str
    ablated: str | None = None
    ablate: Callable[[Path], Path] = without_spatial_embedding
    ablated_arm: str | None = None


def spatial_ablation(name: str, recipe: Recipe) -> dict:
    """The ablation fields of a spatial-arm run (``3d_level0_seed1`` -> results name
    ``3d-ablated_level0_seed1``, arm ``3d-ablated``); none for a run without the embedding."""
    if not recipe.model["spatial"]:
        return {}
    return {"ablated": f"{ABLATED}_{name.split('_', 1)[1]}", "ablated_arm": ABLATED}


LABELS = {
    "rgb": "RGB, no spatial embedding",
    "3d": "RGB-D, spatial tokens",
    ABLATED: "RGB-D model, embedding removed at test",
}


def shown_arms(arms, cells: dict) -> tuple[str, ...]:
    """The protocol's arms, and the ablation when any of its results exist."""
    ablated = any(key.split("/")[0] == ABLATED for key in cells)
    return (*arms, ABLATED) if ablated else tuple(arms)


@contextmanager
def claimed(out: Path, run: str, wait: bool = False) -> Iterator[bool]:
    """Hold ``run``'s lock (a file under ``out/locks``) while it trains and is tested; yields
    whether this process holds it. Drivers may run side by side on one machine: a second one
    that reaches a run another is running is told so (False) and leaves it, or with ``wait``
    (a run the caller depends on) waits for it, instead of training and testing it twice. The
    lock dies with its process, so a killed driver leaves nothing to clean up."""
    path = out / "locks" / f"{run}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            print(f"{run}: another process is running it, left to that one")
            yield False
            return
        yield True


def run_all(
    runs: list[Run],
    folder: ResultsFolder,
    recording: Recording,
    evaluation: Evaluation,
    out: Path,
    workers: int,
    progress: bool,
    ablate: bool = False,
    on_result: Callable[[], object] = lambda: None,
    backend: Backend = LOCAL,
) -> None:
    """Record (once), train and evaluate every run whose results file is not there yet; with
    ``ablate``, also test each run's ablated model (``Run.ablate``), where it has one.
    ``on_result`` runs after each results file is written (the summary is rewritten, so a
    part-run reads too). A run with a crashed episode raises ``CrashedEpisodes`` and writes no
    results file. Recording and evaluation run over ``workers`` of ``backend`` (wrap the call
    in ``fourdvla.jobs.session`` to share one Ray connection); training runs here."""
    todo = [r for r in runs if folder.load(r.name) is None]
    store, pool = store_of(out, recording), (workers, progress, backend)
    if todo:
        record(recording, store, workers, progress, backend)
    for run in todo:
        with claimed(out, run.name) as ours:
            if ours and folder.load(run.name) is None:  # not finished by another meanwhile
                train_and_test(run, folder, store, recording, evaluation, out, *pool)
                on_result()
    for run in runs if ablate else ():
        if run.ablated is None or folder.load(run.name) is None:  # left to another process
            continue
        with claimed(out, run.ablated) as ours:
            if ours and folder.load(run.ablated) is None:
                evaluate_ablated(run, folder, recording, evaluation, out, *pool)
                on_result()


def train_and_test(run: Run, folder, store, recording, evaluation, out, workers, progress, backend):
    """Train one run and test it; write its results file."""
    run_dir = out / "runs" / run.train_dir
    train_s = train_run(run.recipe, store, run_dir, progress)
    counts, episodes = evaluate_run(
        run_dir / "model",
        out / "eval" / run.eval_dir,
        run.azimuths,
        recording,
        evaluation,
        workers,
        progress,
        backend,
    )
    facts = {**run.facts, "train_s": train_s, **training_facts(run_dir)}
    folder.save(run.name, facts | counts, episodes)
    if progress:
        print(f"{run.name}: {counts['successes']}/{counts['episodes']}")


def evaluate_ablated(run: Run, folder, recording, evaluation, out, workers, progress, backend):
    """Test a trained run's model with its spatial embedding removed; write its results."""
    ablated_model = run.ablate(out / "runs" / run.train_dir / "model")
    counts, episodes = evaluate_run(
        ablated_model,
        out / "eval" / f"{run.eval_dir}_{ablated_model.name.removeprefix('model_')}",
        run.azimuths,
        recording,
        evaluation,
        workers,
        progress,
        backend,
    )
    facts = {**run.facts, "arm": run.ablated_arm, "weights_sha256": checkpoint_hash(ablated_model)}
    folder.save(run.ablated, facts | counts, episodes)


def training_facts(run_dir: Path) -> dict:
    """What a results file keeps of a training run: its weights' sha256 (same bytes, same
    model) and its loss curve (every logged term, every ``LOSS_EVERY``-th step and the last)."""
    machine = run_dir / MACHINE_FILE  # the machine of the run's last (re)start
    return {
        "weights_sha256": checkpoint_hash(run_dir / "model"),
        "losses": loss_curve(run_dir / "metrics.jsonl"),
        **({"training_machine": json.loads(machine.read_text())} if machine.exists() else {}),
    }


LOSS_EVERY = 10


def loss_curve(metrics: Path, every: int = LOSS_EVERY) -> dict[str, list[float]]:
    """A run's ``metrics.jsonl`` as columns (``step``, ``loss`` and each loss term), every
    ``every``-th step and the last."""
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    kept = [r for i, r in enumerate(rows) if r["step"] % every == 0 or i == len(rows) - 1]
    skip = {"epoch", "lr", "samples_per_s"}
    names = [k for k in kept[0] if k not in skip] if kept else []
    return {name: [r.get(name) for r in kept] for name in names}


class CrashedEpisodes(RuntimeError):
    """An evaluation in which episodes crashed (raised instead of acting): its results are not a
    measurement of the model, so no results file is written."""


def store_path(out: Path, recording) -> Path:
    """The episode store of ``recording`` under ``out``: named by the hash of what it records
    (tasks, init states, views, size, render mode), so recordings that differ in any of these
    never share a store, and experiments that record the same share one."""
    return Path(out) / f"episodes-{protocol_id(recording)}"


def store_of(out: Path, recording) -> Path:
    """``store_path``, created with a ``recording.json`` that says what it holds."""
    store = store_path(out, recording)
    description = store / "recording.json"
    if not description.exists():
        store.mkdir(parents=True, exist_ok=True)
        write_atomic(description, json.dumps(asdict(recording), indent=2) + "\n")
    return store


EXPERT_FAILED = "expert_failed.json"  # in a store: {trajectory: why the expert left it out}


def record(
    recording: Recording, store: Path, workers: int, progress: bool, backend: Backend = LOCAL
) -> None:
    """Record the trajectories the store lacks (over ``workers`` of ``backend``); with none
    lacking, no simulator worker starts (every resumed experiment, and the demo, which times
    this stage, call it again). A trajectory the expert failed is left out and remembered in
    the store's ``expert_failed.json``, so it is not rolled out again (the expert is
    deterministic). Episodes already there that were recorded otherwise (another render mode or
    size) are refused. A second driver on this machine that needs the same store waits for the
    first to finish recording it rather than record it twice."""
    with claimed(store.parent, store.name, wait=True):
        _record_missing(recording, store, workers, progress, backend)


def _record_missing(recording: Recording, store: Path, workers, progress, backend) -> None:
    recorded = EpisodeStore(store) if (store / "store.json").exists() else ()
    for job in (job for job in recording.jobs(store) if job.name in recorded):
        differ = recorded_otherwise(recorded, job)
        if differ:  # one experiment never mixes render modes or sizes
            raise ValueError(f"out: {store} holds {job.name} recorded otherwise ({differ})")
    expert_failed = expert_failures(store)
    jobs = [
        job
        for job in recording.jobs(store)
        if job.name not in recorded and job.name not in expert_failed
    ]
    if not jobs:
        return
    rows = record_all(jobs, workers=workers, progress=progress, backend=backend)
    dropped = {r["name"]: r["reason"] for r in rows if r["status"] == "skipped"}
    if dropped:  # the arms still share the same data, so go on, but say so
        write_atomic(
            store / EXPERT_FAILED, json.dumps({**expert_failed, **dropped}, indent=2) + "\n"
        )
        print(f"recording: the expert failed {len(dropped)} trajectories, left out: {[*dropped]}")
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        raise RuntimeError(f"recording failed: {failed[0]['name']}: {failed[0]['reason']}")


def expert_failures(store: Path) -> dict[str, str]:
    """The trajectories a store's recording left out because the expert failed them, with why."""
    path = store / EXPERT_FAILED
    return json.loads(path.read_text()) if path.exists() else {}


def train_run(recipe, store: Path, run: Path, progress: bool) -> float:
    """Train (or finish training) one run folder; returns the seconds spent here."""
    tick = time.perf_counter()
    check_recipe(run, recipe)
    if not (run / "model" / "model.safetensors").exists():
        train(recipe, store, run, resume=latest_checkpoint(run) is not None, progress=progress)
    return time.perf_counter() - tick


def evaluate_run(
    checkpoint: Path,
    out: Path,
    azimuths,
    recording: Recording,
    evaluation: Evaluation,
    workers: int,
    progress: bool,
    backend: Backend = LOCAL,
) -> tuple[dict, list[dict]]:
    """Evaluate a checkpoint from ``azimuths`` (rig views; None: the model's own cameras on the
    recording's tasks). Returns its counts per view (``per_view``) or per task (``per_task``)
    with ``crashed`` (0), and the per-episode records; raises ``CrashedEpisodes`` when any
    episode crashed (a re-run, after the cause is fixed, runs those episodes again)."""
    settings = EvalSettings(
        checkpoint,
        out,
        height=recording.size,
        width=recording.size,
        hard_reset=False,
        max_steps=evaluation.max_steps,
        execute=evaluation.execute,
        antialias=recording.antialias,
        reflections=recording.reflections,
    )
    where = {"init_states": evaluation.init_states, "seeds": (0,), "workers": workers}
    where["backend"] = backend
    if azimuths is None:
        info = evaluate_libero(settings, SUITE, recording.tasks, progress=progress, **where)
    else:
        info = evaluate_mvbench(settings, azimuths, recording.tasks, progress=progress, **where)
    if not info["overall"]["complete"]:
        raise RuntimeError(
            f"evaluation of {checkpoint} incomplete: {info['overall']['n_missing']} episodes did "
            f"not run ({'; '.join(info['overall']['worker_errors']) or 'no error reported'}); "
            "run the experiment again to finish them"
        )
    crashed = [e for e in info["per_episode"] if "error" in e]
    if crashed:
        reasons = Counter(e["error"] for e in crashed)
        raise CrashedEpisodes(
            f"evaluation of {checkpoint}: {len(crashed)} of {len(info['per_episode'])} episodes "
            f"crashed ({'; '.join(f'{n} x {r}' for r, n in reasons.items())}); no results file "
            "is written: fix the cause and run the experiment again (it re-runs those episodes)"
        )
    groups: dict[str, list[int]] = {}
    for episode in info["per_episode"]:
        group = episode["group"] if azimuths is not None else f"task{episode['task']}"
        counts = groups.setdefault(group, [0, 0])
        counts[0] += int(episode["success"])
        counts[1] += 1
    counts = {
        "successes": sum(k for k, _ in groups.values()),
        "episodes": sum(n for _, n in groups.values()),
        "crashed": 0,
        "per_view" if azimuths is not None else "per_task": groups,
        "eval_s": info["overall"]["eval_s"],
    }
    return counts, [episode_record(e) for e in info["per_episode"]]


EPISODE_FIELDS = ("key", "group", "task", "init_state", "seed", "success", "steps", "episode_s")


def episode_record(episode: dict) -> dict:
    """What a results folder keeps of one episode (``eval_info.json``'s record, less its paths)."""
    return {k: episode[k] for k in EPISODE_FIELDS if k in episode}
