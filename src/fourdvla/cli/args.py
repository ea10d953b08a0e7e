"""Reading argument values: index lists, comma-separated names, MV-Bench rig views; the
options of where the workers run (``--backend``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from fourdvla.jobs import Backend
from fourdvla.sim.cameras import TEST_AZIMUTHS, TRAIN_AZIMUTHS
from fourdvla.sim.env import RENDER_MODES

# fourdvla.sim.env.RENDER_MODES' names, as the options' type (a test keeps the two equal).
RenderName = Literal["libero", "no-msaa", "fast"]
# fourdvla.jobs.BACKENDS, the same way.
BackendName = Literal["local", "ray"]

RIG_VIEWS = {
    "none": (),
    "train": TRAIN_AZIMUTHS,
    "test": tuple(TEST_AZIMUTHS),
    "all": (*TRAIN_AZIMUTHS, *TEST_AZIMUTHS),
}


def render_flags(mode: str) -> dict[str, bool]:
    """``--render``'s mode as ``LiberoEnv``'s keywords (antialias, reflections)."""
    antialias, reflections = RENDER_MODES[mode]
    return {"antialias": antialias, "reflections": reflections}


def parse_indices(text: str) -> list[int]:
    """ "0-9,12" -> [0, 1, ..., 9, 12]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        low, _, high = part.partition("-")
        try:
            out += list(range(int(low), int(high or low) + 1))
        except ValueError:
            raise ValueError(f"indices: cannot read {text!r}; use e.g. 0-9,12") from None
    return out


def names(text: str) -> tuple[str, ...]:
    """ "agentview,wrist" -> ("agentview", "wrist")."""
    return tuple(name for name in text.split(",") if name)


def rig_azimuths(text: str) -> tuple[int, ...]:
    """A named set of rig views (none, train, test, all) or a list of azimuths like 0,15."""
    return tuple(RIG_VIEWS[text]) if text in RIG_VIEWS else tuple(parse_indices(text))


def recording(args) -> dict:
    """The options ``sim record`` and ``data libero-render`` share: what to render, how large,
    and whether to keep episodes that fail the task."""
    return {
        "cameras": names(args.cameras),
        "rig": rig_azimuths(args.rig),
        "height": args.height,
        "width": args.width,
        "keep_failed": args.keep_failed,
    }


@dataclass(frozen=True)
class Workers:
    """Where the --workers run (``fourdvla.jobs.Backend``): the options of every command that
    runs workers, a nested field without prefix, so the flags are --backend, --address, ..."""

    backend: BackendName = "local"
    """Where the --workers run: processes on this machine, or Ray actors on a cluster (the ray
    extra; docs/cluster.md)."""
    address: str = ""
    """With --backend ray: the cluster, auto (the one this node belongs to), host:6379 or
    ray://host:10001 (empty: a local Ray started for the run)."""
    worker_cpus: float = 1.0
    """With --backend ray: CPUs each worker asks for."""
    retries: int = 2
    """With --backend ray: times a job runs again after its worker died."""


@dataclass(frozen=True)
class EvalWorkers(Workers):
    """``Workers`` with the evaluation's model placement."""

    model_gpus: float | None = None
    """With --backend ray: serve the model from one actor asking for this many GPUs (the
    batched server), the simulators acting through it from CPU workers (None: each worker loads
    the model)."""


def backend(args) -> Backend:
    """The options' ``pool`` (``Workers``) as a ``Backend``: where the ``--workers`` run."""
    where = args.pool
    return Backend(
        where.backend,
        where.address,
        cpus=where.worker_cpus,
        retries=where.retries,
        model_gpus=getattr(where, "model_gpus", None),
    )
