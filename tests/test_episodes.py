"""Re-cutting the episode list (issue 14): at least 40 episodes per group with the fewest episodes
per trajectory, deterministic, no duplicate, never over an existing list without --overwrite."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from navwm.data.gnm import write_data_config, write_splits, write_trajectory
from navwm.eval import episodes as E


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """navwm_a: 12 test trajectories (seen), navwm_b: 25 (counted unseen), all 70 frames; one
    trajectory too short for any episode."""
    r = tmp_path_factory.mktemp("eps")
    rng = np.random.default_rng(0)
    for ds, n in (("navwm_a", 12), ("navwm_b", 25)):
        names = []
        for i in range(n):
            t = 70 if i else 10
            yaw = np.cumsum(rng.uniform(-0.1, 0.1, t))
            pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
            write_trajectory(r, ds, f"t{i}", np.zeros((t, 4, 4, 3), np.uint8), pos, yaw)
            names.append(f"t{i}")
        write_splits(r, ds, [], names)
    write_data_config(r, {"navwm_a": {"metric_waypoint_spacing": 0.25}, "navwm_b": {"metric_waypoint_spacing": 0.25}})
    return r


def counts(eps):
    return {g: sum(e.group == g for e in eps) for g in E.GROUPS}


def test_recut_reaches_the_minimum_with_the_fewest_per_trajectory(root):
    eps, spec = E.recut_episodes(root, min_per_group=40, unseen=("navwm_b",))
    c = counts(eps)
    assert min(c.values()) >= 40
    # 11 usable seen trajectories need 4 episodes each; 3 would give at most 33 seen.
    assert spec.per_trajectory == 4
    fewer = E.make_episodes(root, replace(spec, per_trajectory=spec.per_trajectory - 1), unseen=("navwm_b",))
    assert min(counts(fewer).values()) < 40
    # No piece twice, every episode inside its trajectory and within the length range.
    keys = [(e.dataset, e.traj, e.start, e.goal) for e in eps]
    assert len(set(keys)) == len(keys)
    assert all(spec.min_len <= e.length <= spec.max_len and e.start >= spec.context and e.goal < 70 for e in eps)
    again, _ = E.recut_episodes(root, min_per_group=40, unseen=("navwm_b",))
    assert again == eps


def test_recut_names_the_counts_when_the_data_are_too_few(root):
    with pytest.raises(E.EpisodeError, match="fewer than 500"):
        E.recut_episodes(root, min_per_group=500, unseen=("navwm_b",), max_per_trajectory=3)


def test_cli_writes_a_new_list_and_keeps_an_existing_one(root, tmp_path, capsys):
    out = tmp_path / "episodes.json"
    args = ["--data", str(root), "--out", str(out), "--unseen", "navwm_b"]
    assert E.main(args) == 0
    eps = E.load_episodes(out)
    assert min(counts(eps).values()) >= 40 and counts(eps) == counts(E.recut_episodes(root, unseen=("navwm_b",))[0])
    before = out.read_bytes()
    assert E.main(args + ["--min-per-group", "0"]) == 2  # exists: refused, file untouched
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before
    assert E.main(args + ["--min-per-group", "0", "--overwrite"]) == 0
    assert counts(E.load_episodes(out)) == {"seen": 11, "unseen": 24}  # one per usable trajectory


def test_only_keeps_the_named_trajectories_and_split(root):
    """`only` (the validation carve's trajectories) and `split` select where episodes come from."""
    keep = {"navwm_a": ["t1", "t3"], "navwm_b": ["t2"]}
    eps = E.make_episodes(root, E.EpisodeSpec(), only=keep, unseen=("navwm_b",))
    assert {(e.dataset, e.traj) for e in eps} == {("navwm_a", "t1"), ("navwm_a", "t3"), ("navwm_b", "t2")}
    assert E.make_episodes(root, E.EpisodeSpec(), split="train") == []  # every trajectory is in test here


def test_goal_visibility_in_view_beside_hidden_and_bad_input():
    """The start view's goal classes on a grid with one wall (x in [2, 2.2), y in [-1, 1])."""
    from navwm.scenes.scene import OccupancyGrid

    res = 0.1
    occ = np.zeros((60, 60), bool)  # 6 m x 6 m, origin (-3, -3)
    occ[20:40, 50:52] = True  # the wall: rows y -1..1, cols x 2..2.2
    grid = OccupancyGrid(occupied=occ, origin=np.array([-3.0, -3.0]), resolution=res)
    start = (0.0, 0.0, 0.0)
    assert E.goal_visibility(start, (1.5, 0.3), grid, 90.0) == "in_view"
    assert E.goal_visibility(start, (2.8, 0.0), grid, 90.0) == "hidden"  # behind the wall
    assert E.goal_visibility(start, (0.0, 2.0), grid, 90.0) == "beside"  # 90 degrees left, free
    assert E.goal_visibility((0.0, 0.0, np.pi / 2), (0.0, 2.0), grid, 90.0) == "in_view"  # turned towards it
    assert E.goal_visibility(start, (1.0, 1.2), grid, 90.0) == "beside"  # 50 degrees: outside a 90-degree view
    assert E.goal_visibility(start, (1.0, 1.2), grid, 120.0) == "in_view"
    with pytest.raises(ValueError, match="finite"):
        E.goal_visibility((0.0, float("nan"), 0.0), (1.0, 0.0), grid, 90.0)
    with pytest.raises(ValueError, match="hfov_deg"):
        E.goal_visibility(start, (1.0, 0.0), grid, 0.0)


def test_route_detour_straight_and_round_a_wall():
    """route_detour on the wall grid above: a goal in the open is reached straight (detour 1, no lead
    angle); one behind the wall needs a longer path that first heads off the goal's bearing."""
    from navwm.scenes.scene import OccupancyGrid

    occ = np.zeros((60, 60), bool)
    occ[20:40, 50:52] = True  # x in [2, 2.2), y in [-1, 1]
    occ[[0, -1], :] = occ[:, [0, -1]] = True  # a closed room
    grid = OccupancyGrid(occupied=occ, origin=np.array([-3.0, -3.0]), resolution=0.1)
    free = E.route_detour((-1.0, 0.0, 0.0), (1.5, 0.5), grid)
    assert free["detour"] < 1.05 and free["lead_off_deg"] < 8.0 and abs(free["straight_m"] - np.hypot(2.5, 0.5)) < 1e-9
    behind = E.route_detour((1.0, 0.0, 0.0), (2.7, 0.0), grid)
    # Round the wall's end at y = +-1: at least 2 x hypot(1.1, 1.0) against 1.7 straight.
    assert behind["detour"] > 2 * np.hypot(1.1, 1.0) / 1.7 * 0.95 and behind["lead_off_deg"] > 30.0
    walled = np.ones((60, 60), bool)
    walled[28:32, 10:20] = False  # the start's pocket; the goal in another
    walled[28:32, 40:50] = False
    cut = E.route_detour((-1.5, 0.0, 0.0), (1.5, 0.0), OccupancyGrid(occupied=walled, origin=np.array([-3.0, -3.0]), resolution=0.1))
    assert cut["detour"] is None and cut["lead_off_deg"] is None


def test_cli_validation_and_carve_train_are_the_two_halves_of_the_carve(tmp_path, capsys):
    """--validation cuts from the carve's held-out training scenes, --carve-train from the rest of the
    training scenes (where training states may be collected); the two never share a trajectory, and
    together they cover the training split. Both at once are refused."""
    import json

    root = tmp_path / "root"
    rng = np.random.default_rng(1)
    names = [f"t{i}" for i in range(10)]
    for i, n in enumerate(names):
        yaw = np.cumsum(rng.uniform(-0.1, 0.1, 70))
        pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
        write_trajectory(root, "navwm_office", n, np.zeros((70, 4, 4, 3), np.uint8), pos, yaw)
        (root / "navwm_office" / n / "meta.json").write_text(json.dumps({"scene": {"family": "office", "seed": i % 5}}))
    write_splits(root, "navwm_office", names, [])
    write_data_config(root, {"navwm_office": {"metric_waypoint_spacing": 0.25}})
    lists = {}
    for flag in ("--validation", "--carve-train"):
        out = tmp_path / f"{flag[2:]}.json"
        assert E.main(["--data", str(root), "--out", str(out), flag, "--min-per-group", "0"]) == 0
        lists[flag] = {e.traj for e in E.load_episodes(out)}
    assert lists["--validation"] and lists["--carve-train"] and not lists["--validation"] & lists["--carve-train"]
    assert lists["--validation"] | lists["--carve-train"] == set(names)
    with pytest.raises(SystemExit):
        E.main(["--data", str(root), "--out", str(tmp_path / "x.json"), "--validation", "--carve-train"])
    assert "two halves" in capsys.readouterr().err
