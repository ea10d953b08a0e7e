"""An experiment's results: one JSON per finished run (with its per-episode records beside it),
the protocol id that keeps results of different protocols apart, and the statistics every claim
is worded by: the pooled exact interval and a test with the seed as the unit.

Episodes of one seed share a trained model, so they are not independent draws of the arm: two
seeds of one recipe can differ by more than the episodes' binomial noise (they do here). A claim
therefore rests on the seed-level test (Welch's t-test on the per-seed success rates, and an
exact permutation test over the seeds), reported beside the pooled interval.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, permutation_test, ttest_ind

from fourdvla.durable import write_atomic
from fourdvla.hardware import machine_facts

# A field added to a protocol after runs were made under it carries this metadata: it is left
# out of the protocol id while it holds its default (the value those runs ran with), so their
# results keep their id.
ADDED = {"added_after_runs": True}


def _id_fields(value):
    """A protocol as plain JSON data for its id: dataclasses as dicts, less ``ADDED`` fields at
    their default."""
    if dataclasses.is_dataclass(value):
        kept = {}
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            if f.metadata.get("added_after_runs") and item == f.default:
                continue
            kept[f.name] = _id_fields(item)
        return kept
    if isinstance(value, (list, tuple)):
        return [_id_fields(v) for v in value]
    if isinstance(value, dict):
        return {k: _id_fields(v) for k, v in value.items()}
    return value


def _digest(data: dict) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


def protocol_id(protocol) -> str:
    """A short hash of a protocol: results made under another protocol are never mixed in."""
    return _digest(_id_fields(protocol))


def interval(successes: int, episodes: int) -> tuple[float, float]:
    """The exact (Clopper-Pearson) 95% binomial interval of a success rate, in percent."""
    if episodes == 0:
        return (float("nan"), float("nan"))
    ci = binomtest(successes, episodes).proportion_ci(confidence_level=0.95, method="exact")
    return (100 * ci.low, 100 * ci.high)


def crash_total(results: list[dict]) -> int | None:
    """Crashed episodes over runs; None when a run predates crash counting (its file has no
    ``crashed``)."""
    counts = [r.get("crashed") for r in results]
    return None if any(c is None for c in counts) else sum(counts)


def pooled(results: list[dict], by: str = "view") -> dict:
    """Success over several runs' episodes: the pooled rate with its interval, each seed's rate,
    the spread of the per-seed rates and of the rates per view (or per ``by``: "task"), in
    percent, and the crashed episodes (None where not recorded)."""
    k = sum(r["successes"] for r in results)
    n = sum(r["episodes"] for r in results)
    seeds = [100 * r["successes"] / r["episodes"] for r in results if r["episodes"]]
    views: dict[str, list[int]] = {}
    for r in results:
        for view, (vk, vn) in r[f"per_{by}"].items():
            total = views.setdefault(view, [0, 0])
            total[0] += vk
            total[1] += vn
    view_rates = {v: 100 * vk / vn for v, (vk, vn) in sorted(views.items()) if vn}
    low, high = interval(k, n)
    return {
        "successes": k,
        "episodes": n,
        "pc_success": 100 * k / n if n else float("nan"),
        "ci95": [low, high],
        "seeds": len(results),
        "per_seed": {
            str(r.get("seed", i)): [r["successes"], r["episodes"]] for i, r in enumerate(results)
        },
        "seed_mean": float(np.mean(seeds)) if seeds else float("nan"),
        "seed_std": float(np.std(seeds)) if seeds else float("nan"),
        f"per_{by}": view_rates,
        f"{by}_std": float(np.std(list(view_rates.values()))) if view_rates else float("nan"),
        "crashed": crash_total(results),
    }


def subset(result: dict, views) -> dict:
    """One run's counts restricted to some views (camera names), for ``pooled``."""
    per_view = {v: c for v, c in result["per_view"].items() if v in set(views)}
    return {
        "seed": result["seed"],
        "crashed": result.get("crashed"),
        "successes": sum(k for k, _ in per_view.values()),
        "episodes": sum(n for _, n in per_view.values()),
        "per_view": per_view,
    }


def seed_rates(cell: dict) -> list[float]:
    """A pooled cell's per-seed success rates, in percent."""
    return [100 * k / n for k, n in cell["per_seed"].values() if n]


def seed_test(a: dict, b: dict) -> dict:
    """Is arm ``a`` above or below arm ``b`` with the seed as the unit? Two pooled cells ->
    the difference of the mean per-seed rates (points), Welch's t-test on those rates and an
    exact permutation test of the difference over the seeds (two-sided p each; with n and m
    seeds the permutation p cannot fall below 2 / C(n + m, n))."""
    x, y = np.array(seed_rates(a)), np.array(seed_rates(b))
    out = {
        "seeds": [len(x), len(y)],
        "mean_points": [float(x.mean()) if len(x) else None, float(y.mean()) if len(y) else None],
        "difference_points": float(x.mean() - y.mean()) if len(x) and len(y) else None,
        "welch_t": None,
        "welch_p": None,
        "permutation_p": None,
        "smallest_permutation_p": None,
    }
    if len(x) < 2 or len(y) < 2:
        return out  # one seed a side: no seed-level spread to test against
    if x.var() + y.var() > 0:
        welch = ttest_ind(x, y, equal_var=False)
        out["welch_t"], out["welch_p"] = float(welch.statistic), float(welch.pvalue)
    elif x.mean() != y.mean():  # every seed of each arm alike, the arms apart
        out["welch_t"], out["welch_p"] = math.copysign(math.inf, x.mean() - y.mean()), 0.0
    permuted = permutation_test(
        (x, y),
        lambda u, v, axis: np.mean(u, axis=axis) - np.mean(v, axis=axis),
        permutation_type="independent",
        alternative="two-sided",
        n_resamples=math.inf,
        vectorized=True,
    )
    out["permutation_p"] = float(permuted.pvalue)
    out["smallest_permutation_p"] = 2 / math.comb(len(x) + len(y), len(x))
    return out


def tests_table(tests: dict[str, dict]) -> str:
    """The seed-level tests as a markdown table (comparison -> ``seed_test``'s result)."""
    lines = [
        "| comparison (seed-level) | difference of seed means | seeds | Welch p | "
        "permutation p (smallest possible) |",
        "|---|---|---|---|---|",
    ]

    def p(value):
        return "-" if value is None else f"{value:.3f}"

    for name, t in tests.items():
        diff = t["difference_points"]
        lines.append(
            f"| {name} | {'-' if diff is None else f'{diff:+.1f} points'} | "
            f"{t['seeds'][0]} vs {t['seeds'][1]} | {p(t['welch_p'])} | "
            f"{p(t['permutation_p'])} ({p(t['smallest_permutation_p'])}) |"
        )
    return "\n".join(lines) + "\n"


def crashes(cell: dict) -> str:
    """A cell's crashed episodes as a table shows them."""
    return "n/r" if cell.get("crashed") is None else str(cell["crashed"])


class ResultsFolder:
    """One JSON per finished run under ``root``, all made under one protocol, each with its
    per-episode records in ``<run>.episodes.jsonl``.

    The seeds are not part of what makes results comparable: a protocol may be given more
    seeds after some ran, and a file made under the same protocol with other seeds is read."""

    def __init__(self, root: str | Path, protocol, experiment: str):
        self.root = Path(root)
        self.protocol, self.experiment = protocol, experiment
        self.id = protocol_id(protocol)

    def path(self, run: str) -> Path:
        return self.root / f"{run}.json"

    def episodes_path(self, run: str) -> Path:
        return self.root / f"{run}.episodes.jsonl"

    def load(self, run: str) -> dict | None:
        """A run's results, None when it has not finished; ValueError for results of another
        protocol or a run with crashed episodes (fix the cause, delete the file, run again)."""
        path = self.path(run)
        if not path.exists():
            return None
        result = json.loads(path.read_text())
        if not self._same_protocol(result):
            raise ValueError(
                f"results: {path} was made under another protocol ({result.get('protocol_id')}, "
                f"now {self.id}); move it away or use another --results folder"
            )
        if result.get("crashed"):
            raise ValueError(
                f"results: {path} has {result['crashed']} crashed episodes "
                f"({'; '.join(result.get('crash_reasons', [])) or 'no reason recorded'}): a "
                "crash is not a failure; fix its cause, delete the file and run again"
            )
        return result

    def _same_protocol(self, result: dict) -> bool:
        """Made under this protocol, or under it with other seeds (more seeds keep the runs)."""
        if result.get("protocol_id") == self.id:
            return True
        stored = result.get("protocol")
        if not isinstance(stored, dict) or "seeds" not in stored:
            return False
        with_its_seeds = dataclasses.replace(self.protocol, seeds=tuple(stored["seeds"]))
        return protocol_id(with_its_seeds) == result.get("protocol_id")

    def write_summary(self, summary: dict, table: str) -> None:
        """Write the experiment's ``summary.json`` and ``table.md`` (each through a temporary
        file: a report cut short leaves the previous one whole)."""
        self.root.mkdir(parents=True, exist_ok=True)
        write_atomic(self.root / "summary.json", json.dumps(summary, indent=2) + "\n")
        write_atomic(self.root / "table.md", table)

    def save(self, run: str, result: dict, episodes: list[dict] = ()) -> dict:
        """Write a finished run's results (and its episodes' records first: a results file
        never names records that are not there)."""
        result = {
            "experiment": self.experiment,
            "run": run,
            "protocol_id": self.id,
            "protocol": dataclasses.asdict(self.protocol),
            "machine": machine_facts(),
            **result,
        }
        self.root.mkdir(parents=True, exist_ok=True)
        if episodes:
            lines = "".join(json.dumps(e, sort_keys=True) + "\n" for e in episodes)
            write_atomic(self.episodes_path(run), lines)
        write_atomic(self.path(run), json.dumps(result, indent=2) + "\n")
        return result
