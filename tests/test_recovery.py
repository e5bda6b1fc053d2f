"""Recovery recordings (issue 14): they start facing an obstacle nearly in contact (or off the
route with a large heading error), end free at their goal as one GNM piece, and the generator
writes them deterministically beside unchanged nominal routes."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from navwm.data import generate as gen
from navwm.data.gnm import GNMRoot
from navwm.data.spec import SpecError, load_spec, parse_spec
from navwm.robot.driver import RECOVERY_KINDS, DriverConfig, split_by_progress
from navwm.robot.planner import Planner, dilate
from navwm.robot.recovery import drive_recovery, ray_clearance
from navwm.scenes import build_scene

SPEC = {
    "version": 1,
    "global_seed": 7,
    "image": {"width": 32, "height": 32, "hfov_deg": 90.0},
    "driver": {"max_steps": 40, "recovery": {"drive_m": 4.0}},
    "recovery_share": 0.5,
    "families": {"office": {"role": "seen", "train_seeds": [0], "test_seeds": [5], "routes_per_scene": 2}},
}


def check_recovery(scene, positions, yaws, kind, goal, cfg: DriverConfig) -> None:
    """The contract of a recovery recording (navwm.robot.recovery)."""
    grid, rc = scene.occupancy, cfg.recovery
    assert grid.is_free(positions).all(), "a recovery recording entered the inflated geometry"
    if kind in ("wall", "corner"):
        # Facing an obstacle nearly in contact: less clearance ahead than the minimum step.
        front = ray_clearance(grid, positions[0], yaws[0], 1.0)
        assert front <= rc.contact_m < cfg.kinematics.min_step
        assert ray_clearance(grid, positions[0], yaws[0], 1.0, step_m=0.002) <= rc.contact_m + 0.01
        if kind == "corner":
            side = min(ray_clearance(grid, positions[0], yaws[0] + s * math.pi / 2, 1.0) for s in (1, -1))
            assert side <= rc.corner_side_m
    # It ends free (outside the execution margin too) and at its goal, as one GNM piece.
    assert bool(dilate(grid, cfg.exec_margin_m).is_free(positions[-1]))
    assert np.linalg.norm(positions[-1] - goal) < cfg.goal_tolerance_m
    assert split_by_progress(positions, yaws) == [(0, len(positions))]


def test_recovery_drives_start_in_contact_and_end_free_at_their_goal():
    scene = build_scene("office", 1)
    cfg = DriverConfig()
    planner = Planner(scene.occupancy, cfg.planner)
    seen = {}
    for k in range(12):
        rec = drive_recovery(scene, np.random.default_rng([3, k]), cfg, planner)
        if rec is None:  # an attempt may fail; the generator retries with the same stream
            continue
        check_recovery(scene, rec.positions, rec.yaws, rec.kind, rec.goal, cfg)
        seen[rec.kind] = seen.get(rec.kind, 0) + 1
        if rec.kind in ("wall", "corner"):
            # It had to turn away from the obstacle before driving on (it may turn back later).
            turned = np.abs(np.angle(np.exp(1j * (rec.yaws[: rec.recovery_steps + 1] - rec.yaws[0]))))
            assert rec.recovery_steps >= 1 and turned.max() > 0.3
        # Long enough for the training goal offsets of the episode range.
        assert len(rec) >= 40
    assert set(seen) == set(RECOVERY_KINDS), seen


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    base = tmp_path_factory.mktemp("rec")
    (base / "spec.json").write_text(json.dumps(SPEC))
    spec = load_spec(base / "spec.json")
    gen.generate(spec, base / "a", workers=1, progress=False)
    return spec, base / "a"


def test_generator_writes_recovery_recordings(generated):
    spec, out = generated
    root = GNMRoot(out)
    cfg = spec.driver_config()
    assert spec.recovery_routes(2) == 2 and spec.recovery_routes(3) == 3  # share 0.5: as many as the nominal trajectories
    for seed, split in ((0, "train"), (5, "test")):
        names = root.traj_names("navwm_office", split)
        rec = [n for n in names if "_rec" in n]
        man = json.loads((out / "_manifests" / "navwm_office" / f"scene_{seed:04d}.json").read_text())
        assert man["recovery_routes"] == spec.recovery_routes(len(names) - len(rec)) == len(rec) + man["recovery_missing"]
        assert rec == [gen.recovery_name("office", seed, k) for k in range(len(rec))] and len(rec) >= 2
        assert all(n.startswith(f"office_s{seed:04d}_r0") for n in names if n not in rec)
        scene = build_scene("office", seed)
        for n in rec:
            tr = root.load_trajectory("navwm_office", n)
            info = tr.meta["route"]["recovery"]
            assert info["kind"] in RECOVERY_KINDS and tr.meta["split"] == split
            check_recovery(scene, tr.position, tr.yaw, info["kind"], np.asarray(info["goal"]), cfg)
            assert abs(ray_clearance(scene.occupancy, tr.position[0], tr.yaw[0], 1.0) - info["front_clearance_m"]) < 1e-6


def test_recovery_generation_is_deterministic_and_leaves_nominal_routes_alone(generated, tmp_path):
    spec, out = generated
    gen.generate(spec, tmp_path / "b", workers=1, progress=False)
    files = lambda root: {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}  # noqa: E731
    a, b = files(out), files(tmp_path / "b")
    assert sorted(a) == sorted(b) and not [k for k in a if a[k] != b[k]]
    # Without recovery the nominal trajectories are byte for byte the same (own random streams).
    plain = json.loads(json.dumps(SPEC))
    plain["recovery_share"] = 0.0
    (tmp_path / "plain.json").write_text(json.dumps(plain))
    gen.generate(load_spec(tmp_path / "plain.json"), tmp_path / "c", workers=1, progress=False)
    c = files(tmp_path / "c")
    nominal = [k for k in c if k.startswith("navwm_office/") and "_rec" not in k]
    assert nominal and all(a[k] == c[k] for k in nominal)
    assert not any("_rec" in k for k in c)
    # A folder generated without recovery is completed (not skipped) when the share changes.
    res = gen.generate(spec, tmp_path / "c", workers=1, progress=False)
    assert 0 < sum(r.rendered for r in res) < sum(r.frames for r in res)
    assert files(tmp_path / "c") == a


@pytest.mark.parametrize("share", [1.0, -0.1, "0.2", True])
def test_bad_recovery_share_names_the_field(share):
    bad = json.loads(json.dumps(SPEC))
    bad["recovery_share"] = share
    with pytest.raises(SpecError, match="recovery_share"):
        parse_spec(bad, "my_spec.json")


def test_bad_recovery_config_names_the_field():
    bad = json.loads(json.dumps(SPEC))
    bad["driver"] = {"recovery": {"contact_m": 0.05}}  # below the gap range it must contain
    with pytest.raises(SpecError, match="driver.*gap_range_m"):
        parse_spec(bad, "my_spec.json")
    bad["driver"] = {"recovery": {"kind_probs": [0.5, 0.5]}}
    with pytest.raises(SpecError, match="kind_probs"):
        parse_spec(bad, "my_spec.json")


def test_shipped_spec_has_a_recovery_share_of_20_to_30_percent():
    spec = load_spec(Path(__file__).resolve().parents[1] / "scenes" / "benchmark.json")
    assert 0.2 <= spec.recovery_share <= 0.3
    # Per scene, rounded: a seen scene's 5 routes give ~7 trajectories, forest's 7 routes ~10.
    for p in (6, 7, 8, 10):
        n = spec.recovery_routes(p)
        assert 0.2 <= n / (n + p) <= 0.3, (p, n)


def test_episodes_start_on_nominal_routes_unless_recovery_is_asked_for(generated):
    """Closed-loop episodes are cut from the recorded expert routes; the recovery recordings of the
    test scenes (which start in contact) only with EpisodeSpec(recovery=True)."""
    from navwm.eval import episodes as E

    _, out = generated
    spec = E.EpisodeSpec(min_len=4, max_len=8, context=1)
    nominal = E.make_episodes(out, spec)
    both = E.make_episodes(out, dataclasses.replace(spec, recovery=True))
    assert nominal and not any("_rec" in e.traj for e in nominal)
    assert any("_rec" in e.traj for e in both)
    assert [e for e in both if "_rec" not in e.traj] == nominal
    tr = GNMRoot(out).load_trajectory("navwm_office", next(e.traj for e in both if "_rec" in e.traj))
    assert E.is_recovery(tr)
