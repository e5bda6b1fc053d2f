"""scripts/retrain-staged: what a multi-session retraining runs next, given what is staged (DRY runs: nothing trains)."""

import os
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "retrain-staged"


def _dry(stage: Path, *args: str, minutes: int | None = None) -> str:
    env = dict(os.environ, STAGE=str(stage), DRY="1")
    if minutes is not None:
        env["MINUTES_LEFT"] = str(minutes)
    res = subprocess.run([str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _stage(stage: Path, *names: str) -> None:
    for n in names:
        (stage / n).mkdir(parents=True, exist_ok=True)
        (stage / n / "model.safetensors").write_bytes(b"x")


def test_a_fresh_stage_trains_the_vae_then_what_fits(tmp_path):
    out = _dry(tmp_path / "stage", minutes=130)
    ran = [line for line in out.splitlines() if line.startswith("would run")]
    assert ran == ["would run: scripts/train-recipe data", "would run: scripts/train-recipe vae", "would run: scripts/train-recipe cache",
                   "would run: scripts/train-recipe navwm1 navwm2 critic weights export"]  # fmt: skip
    assert "vint (~40 min) does not fit" in out


def test_staged_models_are_skipped_and_the_staged_vae_is_used(tmp_path):
    stage = tmp_path / "stage"
    _stage(stage, "vae/final", "navwm", "vint")
    out = _dry(stage)
    assert f"the staged VAE {stage}/vae/final" in out and "train-recipe vae" not in out
    ran = [line.removeprefix("would run: scripts/train-recipe ") for line in out.splitlines() if line.startswith("would run")]
    assert ran == ["data", "cache", "nomad export", "gmm export", "diffusion export", "no_reasoning no_reasoning2 export"]


def test_status_counts_what_is_left(tmp_path):
    stage = tmp_path / "stage"
    _stage(stage, "vae/final", "navwm", "vint", "nomad", "gmm_head", "diffusion_head")
    out = _dry(stage, "--status")
    assert "navwm_no_reasoning  not staged" in out and "left: ~63 min" in out
    _stage(stage, "navwm_no_reasoning")
    assert "left: ~0 min" in _dry(stage, "--status")
    assert "would run: scripts/train-recipe cache" not in _dry(stage)  # nothing left: no cache either


def test_a_bad_minutes_left_is_refused_with_its_value(tmp_path):
    env = dict(os.environ, STAGE=str(tmp_path / "stage"), DRY="1", MINUTES_LEFT="ninety")
    res = subprocess.run([str(SCRIPT)], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "MINUTES_LEFT must be a whole number of minutes, got 'ninety'" in res.stderr
