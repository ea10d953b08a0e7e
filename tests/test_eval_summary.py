"""eval_info.json's figures against a direct computation, on records with real successes (the
closed-loop tests run an untrained model, which never succeeds)."""

import itertools

import numpy as np

from fourdvla.eval.report import summarise


def test_summary_rates_and_seed_statistics():
    rng = np.random.default_rng(0)
    records = [
        {
            "key": f"{group}/{task}/{init}/{seed}",
            "group": group,
            "suite": "libero_spatial",
            "task": task,
            "init_state": init,
            "seed": seed,
            "success": bool(rng.random() < 0.4 + 0.2 * task),
            "sum_reward": float(rng.random()),
            "max_reward": 1.0,
        }
        for group, task, init, seed in itertools.product(
            ["mv_000", "mv_090"], range(3), range(4), range(2)
        )
    ]
    info = summarise(records, {"p": 1}, eval_s=48.0, missing=["x/0/0/0"], worker_errors=["died"])

    def rate(rs):
        return 100.0 * np.mean([r["success"] for r in rs])

    for entry in info["per_task"]:
        rs = [
            r for r in records if (r["group"], r["task"]) == (entry["task_group"], entry["task_id"])
        ]
        m = entry["metrics"]
        assert m["successes"] == [r["success"] for r in rs]
        np.testing.assert_allclose(m["pc_success"], rate(rs))
        per_seed = [rate([r for r in rs if r["seed"] == s]) for s in range(2)]
        assert list(m["pc_success_per_seed"]) == ["0", "1"]
        np.testing.assert_allclose(list(m["pc_success_per_seed"].values()), per_seed)
        np.testing.assert_allclose(m["pc_success_mean"], np.mean(per_seed))
        np.testing.assert_allclose(m["pc_success_std"], np.std(per_seed))  # population std
    assert len(info["per_task"]) == 6
    for group, g in info["per_group"].items():
        rs = [r for r in records if r["group"] == group]
        assert g["n_episodes"] == 24
        np.testing.assert_allclose(g["pc_success"], rate(rs))
        np.testing.assert_allclose(g["avg_sum_reward"], np.mean([r["sum_reward"] for r in rs]))
    overall = info["overall"]
    assert overall["n_episodes"] == 48
    np.testing.assert_allclose(overall["pc_success"], rate(records))
    assert overall["eval_ep_s"] == 1.0
    assert not overall["complete"] and overall["n_missing"] == 1
    assert overall["worker_errors"] == ["died"] and info["protocol"] == {"p": 1}
