"""navwm-figures on a tiny generated benchmark and tiny checkpoints: every picture is written and
shows something (not blank), figures.json lists what was drawn, and a checkpoint without a world
model still gets its reasoning figures while the imagined frames and the rollout are skipped with
the reason given."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from navwm.data import generate as gen
from navwm.data.spec import parse_spec
from navwm.eval import episodes as E
from navwm.eval import figures
from navwm.model.config import preset
from navwm.model.navwm import NavWM

from test_eval_report import ANCHORS, SPEC  # the same tiny benchmark and anchors as the evaluation suite's tests


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    base = tmp_path_factory.mktemp("figures")
    data = base / "data"
    gen.generate(parse_spec(SPEC), data, progress=False)
    spec = E.EpisodeSpec(min_len=8, max_len=12, context=2)
    E.save_episodes(base / "episodes.json", E.make_episodes(data, spec), spec, source=str(data))
    cfg = preset("tiny")
    ck = {}
    variants = {"navwm": {}, "no_wm": {"world_model": dataclasses.replace(cfg.world_model, enabled=False)},
                "no_traj": {"trajectory": dataclasses.replace(cfg.trajectory, enabled=False)}}  # fmt: skip
    for name, over in variants.items():
        torch.manual_seed(0)
        m = NavWM(preset("tiny", **over))
        m.set_anchors(ANCHORS)
        ck[name] = m.save_pretrained(base / "ckpt" / name)
    return base, data, ck


def _assert_picture(path):
    assert path.is_file(), path
    assert path.stat().st_size > 2048, f"{path.name}: only {path.stat().st_size} bytes"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3 and min(img.shape[:2]) > 200, path.name
    assert img.reshape(-1, 3).std(0).max() > 10, f"{path.name} is (nearly) uniform"


def test_figures_of_a_full_checkpoint(bench, capsys):
    base, data, ck = bench
    out = base / "full"
    argv = ["--ckpt", str(ck["navwm"]), "--data", str(data), "--out", str(out), "--samples", "2", "--episodes", str(base / "episodes.json")]
    assert figures.main(argv) == 0
    log = capsys.readouterr().out
    rep = json.loads((out / "figures.json").read_text())
    samples = rep["samples"]
    assert rep["scorer"] == "latent_intent"  # no critic / foresight weights in this checkpoint: the paper's scorer
    assert [s["group"] for s in samples] == ["seen", "seen", "unseen"] and samples[-1]["family"] == "forest"
    assert samples[0]["entry"] != samples[1]["entry"]  # evenly spaced, not the same sample twice
    expected = [f"{kind}_{i}.png" for i in range(3) for kind in ("candidates", "reasoning")] + ["rollout.png"]
    assert sorted(rep["files"]) == sorted(expected) and rep["skipped"] == []
    for name in expected:
        _assert_picture(out / name)
    assert not list(out.glob(".*tmp*")), "temporary files left behind"
    for s in samples:
        assert len(s["probs"]) == 4 and len(s["scores"]) == 4 and np.isfinite(s["scores"]).all()
        assert s["chosen"] == int(np.argmax(s["scores"])) and s["imagined"]  # the default scorer's winner
        assert 0 <= s["closest"] < 4 and s["closest"] == int(np.argmin(s["candidate_ate"]))
        assert s["reasoning"]["resolution"] == 8 and 0.0 <= s["reasoning"]["semantic_accuracy"] <= 1.0
        assert s["reasoning"]["depth_abs_rel"] >= 0.0
    ro = rep["rollout"]
    assert ro["mode"] == "closed_loop" and ro["policy"] == "foresight" and ro["steps"] >= 1 and "path" not in ro
    assert ro["filmstrip_steps"][0] == 0 and ro["filmstrip_steps"][-1] == ro["steps"]
    assert "rollout " in log and "success" in log and "ATE" in log and "wall" in log
    # Deterministic picks: the same samples again (evenly spaced, goal always shown).
    cfg = preset("tiny")
    picks = figures.select_samples(data, cfg, 2, 0)
    again = [f"{p['dataset'].entry(p['index'])[0]}/{p['dataset'].entry(p['index'])[1]}/{p['dataset'].entry(p['index'])[2]}" for p in picks]
    assert again == [s["entry"] for s in samples]
    assert all(p["dataset"].cfg.goal_mask_prob == 0.0 for p in picks)

def test_checkpoint_without_world_model_skips_imagination(bench, capsys):
    base, data, ck = bench
    out = base / "no_wm"
    argv = ["--ckpt", str(ck["no_wm"]), "--data", str(data), "--out", str(out), "--samples", "1", "--episodes", str(base / "episodes.json")]
    assert figures.main(argv) == 0
    log = capsys.readouterr().out
    rep = json.loads((out / "figures.json").read_text())
    assert sorted(rep["files"]) == sorted(["candidates_0.png", "reasoning_0.png", "candidates_1.png", "reasoning_1.png"])
    for name in rep["files"]:
        _assert_picture(out / name)
    assert not (out / "rollout.png").exists() and rep["rollout"] is None
    skipped = {s["figure"]: s["reason"] for s in rep["skipped"]}
    assert set(skipped) == {"the imagined frames of candidates_0.png", "the imagined frames of candidates_1.png", "rollout.png"}
    assert all("no world model" in why for why in skipped.values())
    assert "skipped the imagined frames of candidates_0.png: the checkpoint has no world model" in log
    assert "skipped rollout.png" in log
    s = rep["samples"][0]
    assert s["scores"] is None and s["chosen"] is None and not s["imagined"] and s["most_probable"] == int(np.argmax(s["probs"]))


def test_checkpoint_without_trajectory_head_draws_reasoning_only(bench, capsys):
    base, data, ck = bench
    out = base / "no_traj"
    assert figures.main(["--ckpt", str(ck["no_traj"]), "--data", str(data), "--out", str(out), "--samples", "1", "--episodes", str(base / "episodes.json")]) == 0
    log = capsys.readouterr().out
    rep = json.loads((out / "figures.json").read_text())
    assert sorted(rep["files"]) == ["reasoning_0.png", "reasoning_1.png"] and not list(out.glob("candidates_*.png"))
    assert {s["figure"] for s in rep["skipped"]} == {"candidates_0.png", "candidates_1.png", "rollout.png"}
    assert all("no trajectory head" in s["reason"] for s in rep["skipped"]) and "skipped candidates_0.png: the checkpoint has no trajectory head" in log
    _assert_picture(out / "reasoning_0.png")


def test_helpers():
    assert figures.evenly_spaced(10, 1) == [5] and figures.evenly_spaced(10, 3) == [1, 5, 8] and figures.evenly_spaced(2, 5) == [0, 1]
    assert figures.evenly_spaced(0, 3) == []
    gt = np.array([[0.0, 2.0], [4.0, 1.0]])
    assert figures.depth_abs_rel(np.array([[9.0, 3.0], [2.0, 1.0]]), gt) == pytest.approx((0.5 + 0.5 + 0.0) / 3)
    assert np.isnan(figures.depth_abs_rel(np.ones((2, 2)), np.zeros((2, 2))))
    ids = np.array([[1, 2], [3, 255]], np.uint8)
    assert figures.pixel_accuracy(np.array([[1, 0], [3, 7]]), ids) == pytest.approx(2 / 3)
    rgb = figures.colour_semantic(ids)
    assert rgb.shape == (2, 2, 3) and tuple(rgb[0, 0]) == figures.SEMANTIC_PALETTE[1] and tuple(rgb[1, 1]) == (128, 128, 128)
    feat = np.random.default_rng(0).normal(size=(2, 5, 4, 4))
    rgb = figures.features_to_rgb(feat)
    assert rgb.shape == (2, 4, 4, 3) and rgb.dtype == np.uint8 and rgb.std() > 0
    canvas = figures.mosaic([[np.zeros((4, 4, 3), np.uint8), None]], size=8, gap=2)
    assert canvas.shape == (8, 18, 3) and (canvas[:, :8] == 0).all() and (canvas[:, 8:] == 255).all()
    with pytest.raises(SystemExit, match="--samples must be >= 1"):
        figures.main(["--out", "/nonexistent", "--samples", "0"])


def test_figures_take_the_scorer_they_are_given(bench):
    """--scorer picks the planner's scorer of the candidate figures (eval-report passes the report's)."""
    base, data, ck = bench
    out = base / "ssim"
    argv = ["--ckpt", str(ck["navwm"]), "--data", str(data), "--out", str(out), "--samples", "1", "--episodes", str(base / "episodes.json"),
            "--scorer", "ssim"]
    assert figures.main(argv) == 0
    rep = json.loads((out / "figures.json").read_text())
    assert rep["scorer"] == "ssim"
    assert all(s["chosen"] == int(np.argmax(s["scores"])) for s in rep["samples"])


def test_a_scorer_the_checkpoint_cannot_run_or_does_not_know_is_one_message(bench, capsys):
    """--scorer foresight on a checkpoint without its critic / weights, or an unknown name: a clear exit."""
    base, data, ck = bench
    argv = ["--ckpt", str(ck["navwm"]), "--data", str(data), "--out", str(base / "bad"), "--samples", "1", "--episodes", str(base / "episodes.json")]
    with pytest.raises(SystemExit) as e:
        figures.main(argv + ["--scorer", "foresight"])
    assert str(e.value).startswith("navwm-figures: ") and "foresight" in str(e.value)
    with pytest.raises(SystemExit) as e:
        figures.main(argv + ["--scorer", "nonsense"])
    assert e.value.code == 2 and "invalid choice: 'nonsense'" in capsys.readouterr().err
