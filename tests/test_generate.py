"""navwm-generate on a tiny spec: determinism, resume after a crash, splits / config, spec errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from navwm.data import generate as gen
from navwm.data.dataset import NavSampleDataset
from navwm.data.gnm import GNMRoot
from navwm.data.spec import SpecError, load_spec, parse_spec

TINY = {
    "version": 1,
    "global_seed": 7,
    "image": {"width": 32, "height": 32, "hfov_deg": 90.0},
    "driver": {"max_steps": 30},
    "families": {
        "warehouse": {"role": "seen", "train_seeds": [0], "test_seeds": [5], "routes_per_scene": 1},
        "forest": {"role": "unseen", "train_seeds": [], "test_seeds": [3], "routes_per_scene": 1},
    },
}


def _spec_file(tmp_path: Path, obj: dict) -> Path:
    p = tmp_path / "spec.json"
    p.write_text(json.dumps(obj))
    return p


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("gen")
    spec = load_spec(_spec_file(base, TINY))
    out = base / "a"
    results = gen.generate(spec, out, workers=1, progress=False)
    return spec, out, results


def test_generated_layout_and_config(first_run):
    spec, out, results = first_run
    root = GNMRoot(out)
    assert root.datasets == ["navwm_forest", "navwm_warehouse"]
    assert root.traj_names("navwm_forest", "train") == []  # the unseen family is never trained on
    assert root.traj_names("navwm_forest", "test")
    train, test = root.traj_names("navwm_warehouse", "train"), root.traj_names("navwm_warehouse", "test")
    assert train and test and not set(train) & set(test)
    assert all(n.startswith("warehouse_s0000_") for n in train) and all(n.startswith("warehouse_s0005_") for n in test)
    # metric_waypoint_spacing is the measured mean step length of the dataset's trajectories.
    for ds in root.datasets:
        steps = []
        for split in ("train", "test"):
            for n in root.traj_names(ds, split):
                tr = root.load_trajectory(ds, n)
                steps.append(np.linalg.norm(np.diff(tr.position, axis=0), axis=1))
                assert tr.meta["scene"]["family"] == ds.removeprefix("navwm_")
                assert tr.meta["camera"]["width"] == 32 and tr.depth is not None and tr.semantic is not None
                assert len(tr) <= 30
        # The config rounds to 6 decimals.
        torch.testing.assert_close(torch.tensor(root.spacing(ds), dtype=torch.float64),
                                   torch.tensor(np.concatenate(steps).mean()), atol=1e-6, rtol=0)  # fmt: skip
    frame = root.read_frame(root.load_trajectory("navwm_warehouse", train[0]).frames[0])
    assert frame.shape == (32, 32, 3) and frame.std() > 5  # rendered, textured, not blank


def test_generated_data_feeds_the_dataset(first_run):
    _, out, _ = first_run
    ds = NavSampleDataset(out, "test", datasets=["navwm_warehouse"])
    item = ds[len(ds) // 2]
    assert bool(item["has_depth"]) and bool(item["has_semantic"])
    assert item["future_depth"].max() > 0 and (item["future_semantic"] < 14).all()


def test_second_run_is_byte_identical(first_run, tmp_path):
    spec, out, _ = first_run
    gen.generate(spec, tmp_path / "b", workers=1, progress=False)
    a, b = _tree(out), _tree(tmp_path / "b")
    assert sorted(a) == sorted(b)
    diff = [k for k in a if a[k] != b[k]]
    assert not diff, f"files differ between two runs: {diff[:5]}"


def test_interrupted_run_leaves_no_partial_trajectory_and_resumes(first_run, tmp_path, monkeypatch):
    import navwm.data.gnm as gnm

    spec, out, _ = first_run
    real = gnm._imwrite
    calls = {"n": 0}

    def crash(path, img, params=None):
        calls["n"] += 1
        if calls["n"] == 135:  # mid second trajectory (3 images per frame, the first has <= 30 frames)
            raise KeyboardInterrupt("simulated crash")
        real(path, img, params)

    monkeypatch.setattr(gnm, "_imwrite", crash)
    crashed = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        gen.generate(spec, crashed, workers=1, progress=False)
    # Every trajectory folder under its final name is complete; no temporary folder remains.
    for d in crashed.glob("navwm_*/*"):
        assert not d.name.startswith("."), f"temporary folder left behind: {d}"
        n = len(gnm.read_traj_data(d))
        assert len(list(d.glob("*.jpg"))) == n and len(list((d / "depth").glob("*.png"))) == n
    monkeypatch.setattr(gnm, "_imwrite", real)
    results = gen.generate(spec, crashed, workers=1, progress=False)  # resume
    assert sum(r.rendered for r in results) < sum(r.frames for r in results)  # something was reused
    a, c = _tree(out), _tree(crashed)
    assert sorted(a) == sorted(c) and all(a[k] == c[k] for k in a)
    # A third run finds everything complete and renders nothing.
    assert sum(r.rendered for r in gen.generate(spec, crashed, workers=1, progress=False)) == 0


def test_unknown_family_names_it(tmp_path):
    bad = json.loads(json.dumps(TINY))
    bad["families"]["atlantis"] = {"role": "seen", "train_seeds": [0], "test_seeds": [1], "routes_per_scene": 1}
    path = _spec_file(tmp_path, bad)
    with pytest.raises(SpecError) as e:
        load_spec(path)
    assert "atlantis" in str(e.value) and str(path) in str(e.value)


@pytest.mark.parametrize(
    "mutate, field",
    [(lambda s: s["families"]["forest"].update(train_seeds=[1]), "families.forest.train_seeds"),
     (lambda s: s["families"]["warehouse"].update(role="unseen"), "families.warehouse"),
     (lambda s: s["families"]["warehouse"].update(test_seeds=[0]), "families.warehouse"),
     (lambda s: s["image"].update(hfov_deg=200), "image.hfov_deg"),
     (lambda s: s.update(driver={"max_stepz": 3}), "driver"),
     (lambda s: s.pop("global_seed"), "global_seed")],
)  # fmt: skip
def test_bad_spec_names_field(tmp_path, mutate, field):
    bad = json.loads(json.dumps(TINY))
    mutate(bad)
    with pytest.raises(SpecError) as e:
        parse_spec(bad, "my_spec.json")
    assert "my_spec.json" in str(e.value) and field in str(e.value)


def test_cli_reports_bad_spec(tmp_path, capsys):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    assert gen.main(["--spec", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert str(path) in capsys.readouterr().err


def test_shipped_benchmark_spec_is_valid():
    spec = load_spec(Path(__file__).resolve().parents[1] / "scenes" / "benchmark.json")
    assert spec.image.width == 64 and spec.image.height == 64 and spec.image.hfov_deg == 90.0
    assert spec.families["forest"].role == "unseen" and not spec.families["forest"].train_seeds
    seen = [f for f in spec.families.values() if f.role == "seen"]
    assert len(seen) >= 4 and all(f.train_seeds and f.test_seeds for f in seen)
    cfg = yaml.safe_dump({f.dataset: 1 for f in spec.families.values()})
    assert "navwm_office" in cfg


@pytest.mark.parametrize("name, role", [("fresh_validation.json", "seen"), ("fresh_validation_unseen.json", "unseen")])
def test_fresh_validation_specs_hold_new_scenes_of_one_role(name, role):
    """scenes/fresh_validation.json (the seen families) and fresh_validation_unseen.json (the unseen forest): the
    benchmark's camera, seed and driver, the families of that role alone, and scene seeds in neither the benchmark's
    train nor its test split (nothing of NavWM trained on them)."""
    root = Path(__file__).resolve().parents[1] / "scenes"
    bench, fresh = load_spec(root / "benchmark.json"), load_spec(root / name)
    assert (fresh.image, fresh.global_seed, fresh.driver, fresh.recovery_share) == (bench.image, bench.global_seed, bench.driver, bench.recovery_share)
    assert set(fresh.families) == {n for n, f in bench.families.items() if f.role == role}
    for family, f in fresh.families.items():
        b = bench.families[family]
        assert f.role == role and not f.train_seeds and len(f.test_seeds) >= 3 and f.routes_per_scene == b.routes_per_scene
        assert not set(f.test_seeds) & (set(b.train_seeds) | set(b.test_seeds)), family


def test_expert_labels_beside_every_trajectory_and_added_to_older_data(first_run, tmp_path):
    """issue 14's expert labels: every trajectory has expert.npz (the expert's next poses from each
    recorded pose along the drive's plan); data written before them gain them on the next run
    without rendering, byte-identical to a fresh run; a folder whose poses are not the generator's
    drive is refused by name."""
    import pickle
    import shutil

    from navwm.data.gnm import EXPERT_FILE, read_expert_poses, read_traj_data

    spec, out, _ = first_run
    root = GNMRoot(out)
    for ds in root.datasets:
        for split in ("train", "test"):
            for n in root.traj_names(ds, split):
                tr = root.load_trajectory(ds, n)
                ex = read_expert_poses(tr.directory, len(tr))
                assert ex is not None and ex.shape == (len(tr), gen.EXPERT_HORIZON, 3)
                # One expert step from each pose moves about the drive's own step length, never backwards.
                step = np.linalg.norm(ex[:-1, 0, :2] - tr.position[:-1], axis=1)
                assert np.median(step) == pytest.approx(np.linalg.norm(np.diff(tr.position, axis=0), axis=1).mean(), rel=0.3)
    old = tmp_path / "old"
    shutil.copytree(out, old)
    for f in old.glob(f"navwm_*/*/{EXPERT_FILE}"):
        f.unlink()
    for m in old.glob(f"{gen.MANIFEST_DIR}/*/*.json"):
        d = json.loads(m.read_text())
        del d["expert_labels"]
        m.write_text(json.dumps(d))
    results = gen.generate(spec, old, workers=1, progress=False)
    assert sum(r.rendered for r in results) == 0
    a, b = _tree(out), _tree(old)
    assert sorted(a) == sorted(b) and all(a[k] == b[k] for k in a)
    # A trajectory whose poses differ from the drive (edited, or another generator's) is named.
    victim = sorted(old.glob(f"navwm_warehouse/*/{EXPERT_FILE}"))[0].parent
    (victim / EXPERT_FILE).unlink()
    td = read_traj_data(victim)
    with open(victim / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": td.position + 0.01, "yaw": td.yaw}, f, protocol=4)
    for m in old.glob(f"{gen.MANIFEST_DIR}/navwm_warehouse/*.json"):
        m.unlink()
    with pytest.raises(RuntimeError, match=victim.name):
        gen.generate(spec, old, workers=1, progress=False)
