"""navwm.eval.failures: how a closed-loop episode ended, from its recorded path alone."""

from __future__ import annotations

import json

import numpy as np
import pytest

from navwm.eval.failures import episode_outcome, load_rollout_files, summarize_outcomes

ROUTE = [[x, 0.0, 0.0] for x in np.linspace(0.0, 4.0, 9)]  # straight east, goal at (4, 0)


def _ep(path, success=False, collisions=0, view="in_view"):
    return {"id": "e", "group": "seen", "goal_at_start": view, "success": success, "path": path, "gt": ROUTE,
            "steps": len(path) - 1, "collisions": collisions}  # fmt: skip


def test_each_outcome_on_a_crafted_path():
    reached = episode_outcome(_ep([[0, 0, 0], [2, 0, 0], [3.8, 0, 0]], success=True))
    assert reached["outcome"] == "reached" and reached["closest_m"] == pytest.approx(0.2)
    # Passed 0.7 m beside the goal and drove on 2 m: a near miss with its overshoot.
    near = episode_outcome(_ep([[0, 0.7, 0], [4, 0.7, 0], [6, 0.7, 0]]))
    assert near["outcome"] == "near miss" and near["closest_m"] == pytest.approx(0.7) and near["overshoot_m"] == pytest.approx(2.0)
    assert near["route_progress"] == 1.0
    wall = episode_outcome(_ep([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]], collisions=2))
    assert wall["outcome"] == "wall" and wall["contact_share"] == pytest.approx(2 / 3) and wall["overshoot_m"] == 0.0
    assert wall["route_progress"] == pytest.approx(0.25)
    lost = episode_outcome(_ep([[0, 0, 0], [0, 3, 0]]))
    assert lost["outcome"] == "lost" and lost["final_m"] == pytest.approx(5.0)


def test_summary_per_goal_class_and_bad_input(tmp_path):
    eps = [_ep([[0, 0, 0], [3.8, 0, 0]], success=True), _ep([[0, 0.7, 0], [4, 0.7, 0]], view="hidden"), _ep([[0, 0, 0], [0, 3, 0]], view="hidden")]
    s = summarize_outcomes(eps)
    assert (s["all"]["n"], s["all"]["reached"], s["all"]["near miss"], s["all"]["lost"]) == (3, 1, 1, 1)
    assert s["hidden"]["n"] == 2 and s["in_view"]["reached"] == 1 and s["hidden"]["near_miss_closest_m"] == pytest.approx(0.7)
    with pytest.raises(ValueError, match="episode bad"):
        episode_outcome({"id": "bad", "path": [[np.nan, 0, 0]], "gt": ROUTE})
    with pytest.raises(ValueError, match="episode e2"):
        episode_outcome({"id": "e2", "gt": ROUTE})
    (tmp_path / "rollouts").mkdir()
    (tmp_path / "rollouts" / "a.json").write_text(json.dumps({"episodes": eps}))
    assert [n for n, _ in load_rollout_files([tmp_path])] == ["a"]
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="broken.json"):
        load_rollout_files([tmp_path / "broken.json"])
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_rollout_files([tmp_path / "nowhere"])


def test_paired_probe_reads_both_file_kinds_and_its_sign_test_is_exact(tmp_path):
    """bench/paired.py: a navwm-eval rollout file and a goal_oracle file of the same episodes, paired per
    group; the exact sign test (e.g. +3 / -0 gives p = 0.25, +5 / -5 gives 1)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("paired", Path(__file__).resolve().parents[1] / "bench" / "paired.py")
    pm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pm)
    assert pm.sign_test(3, 0) == 0.25 and pm.sign_test(0, 0) == 1.0 and pm.sign_test(5, 5) == 1.0
    assert pm.sign_test(10, 0) == pytest.approx(2 / 1024)
    ids = [f"ds/t{i}/0" for i in range(6)]
    base = tmp_path / "rollouts.json"
    base.write_text(json.dumps({"episodes": [{"id": i, "group": "seen" if n < 4 else "unseen", "success": n in (0, 4)} for n, i in enumerate(ids)]}))
    oracle = tmp_path / "oracle.json"
    oracle.write_text(json.dumps({"group": "seen", "runs": {"model": {"episodes": [{"id": i, "success": n in (1, 2, 3)} for n, i in enumerate(ids[:4])]},
                                                         "true": {"episodes": []}}}))  # fmt: skip
    with pytest.raises(ValueError, match="name one"):
        pm.load_run(str(oracle))
    with pytest.raises(ValueError, match="no reading 'x'"):
        pm.load_run(f"{oracle}:x")
    out = pm.compare(pm.load_run(str(base)), pm.load_run(f"{oracle}:model"))
    assert out == {"seen": {"episodes": 4, "base": 1, "new": 3, "wins": 3, "losses": 1, "p": 0.625}}
    (tmp_path / "other.json").write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match="neither"):
        pm.load_run(str(tmp_path / "other.json"))
    with pytest.raises(ValueError, match="share no episode"):
        pm.compare(pm.load_run(str(base)), {"x/y/0": ("seen", True)})
