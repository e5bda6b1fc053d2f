"""Trainer: schedule, resume after an interruption, and torchrun DDP == one process (tiny preset)."""

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from navwm.train.cli import train_main
from navwm.train.schedule import paper_lr

ROOT = Path(__file__).resolve().parents[1]


def test_paper_schedule_shape():
    total, peak = 1000, 1e-3
    assert paper_lr(0, total, peak) == pytest.approx(5e-4)  # starts at peak / 2 (5e-5 -> 1e-4 in the paper)
    warm = 10  # max(min_warmup, 0.5% of 1000)
    assert paper_lr(warm, total, peak) == pytest.approx(peak)
    assert paper_lr(total, total, peak) == pytest.approx(1e-4)  # floor peak / 10
    lrs = [paper_lr(s, total, peak) for s in range(warm, total)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))


def _losses(run: Path) -> list[tuple[int, float]]:
    with (run / "stage1" / "metrics_stage1.csv").open() as f:
        return [(int(r["step"]), float(r["total"])) for r in csv.DictReader(f)]


def _args(run, *extra):
    return ["--preset", "tiny", "--out", str(run), "--data", "synthetic:24", "--steps", "6", "--batch", "4",
            "--log-every", "1", "--ckpt-every", "3", "--threads", "1", *extra]


def test_resume_continues_the_same_loss_curve(tmp_path):
    train_main(_args(tmp_path / "straight"))
    train_main(_args(tmp_path / "split", "--stop-after", "3"))  # "killed" after its step-3 checkpoint
    assert not (tmp_path / "split" / "stage1" / "final").exists()
    train_main(_args(tmp_path / "split"))  # resumes at step 3
    a, b = _losses(tmp_path / "straight"), _losses(tmp_path / "split")
    assert [s for s, _ in b] == list(range(1, 7))
    for (sa, la), (sb, lb) in zip(a, b):
        assert sa == sb and la == pytest.approx(lb, rel=1e-5, abs=1e-6)
    wa = load_file(str(tmp_path / "straight" / "stage1" / "final" / "model.safetensors"))
    wb = load_file(str(tmp_path / "split" / "stage1" / "final" / "model.safetensors"))
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=1e-5, atol=1e-6)


def test_export_records_the_commit_training_started_at(tmp_path, monkeypatch):
    from navwm.train import trainer

    commits = iter(["aaa111", "bbb222+dirty"])  # the first segment's commit, then the resumed one's
    monkeypatch.setattr(trainer, "git_commit", lambda: next(commits))
    train_main(_args(tmp_path / "r", "--stop-after", "3"))
    train_main(_args(tmp_path / "r"))
    info = json.loads((tmp_path / "r" / "stage1" / "final" / "normalization.json").read_text())
    assert info["git_commit"] == "aaa111" and info["git_commits"] == ["aaa111", "bbb222+dirty"]


def test_stage2_fine_tunes_only_the_world_model(tmp_path):
    train_main(_args(tmp_path / "r"))
    train_main(["--preset", "tiny", "--out", str(tmp_path / "r"), "--stage", "2", "--data", "synthetic:24",
                "--steps", "2", "--batch", "4", "--threads", "1"])
    s1 = load_file(str(tmp_path / "r" / "stage1" / "final" / "model.safetensors"))
    s2 = load_file(str(tmp_path / "r" / "stage2" / "final" / "model.safetensors"))
    changed = {k.split(".")[0] for k in s1 if not torch.equal(s1[k], s2[k])}
    assert "world_model" in changed and not changed - {"world_model", "uncertainty"}
    # The stage-2 checkpoint names what it started from, so its export keeps stage 1's commit.
    info1 = json.loads((tmp_path / "r" / "stage1" / "final" / "normalization.json").read_text())
    info2 = json.loads((tmp_path / "r" / "stage2" / "final" / "normalization.json").read_text())
    assert info2["init"] == {"path": str(tmp_path / "r" / "stage1" / "final"), "step": info1["step"], "git_commit": info1["git_commit"]}
    assert "init" not in info1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_torchrun_two_ranks_equal_one_process_on_the_concatenated_batch(tmp_path):
    common = ["--preset", "tiny", "--data", "synthetic:16", "--steps", "1", "--batch", "8", "--threads", "1", "--lr", "1e-2"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
                    "--master_port", str(_free_port()), "-m", "navwm.train.cli", "--out", str(tmp_path / "ddp"), *common],
                   check=True, env=env, cwd=ROOT, capture_output=True)
    train_main(["--out", str(tmp_path / "single"), *common])
    # The optimizer's first moment after one step is (1 - beta1) * (clipped, DDP-averaged) gradient:
    # it must equal the single process's on the concatenated batch up to float rounding. (Adam's
    # normalised update itself amplifies rounding where a gradient is ~0, so compare gradients.)
    sa = torch.load(tmp_path / "ddp" / "stage1" / "last" / "state.pt", weights_only=True)["optimizer"]["state"]
    sb = torch.load(tmp_path / "single" / "stage1" / "last" / "state.pt", weights_only=True)["optimizer"]["state"]
    assert sa.keys() == sb.keys() and len(sa) > 20
    big = 0
    for k in sa:
        ga, gb = sa[k]["exp_avg"], sb[k]["exp_avg"]
        torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-9)
        big += bool(gb.abs().max() > 1e-6)
    assert big > 20  # gradients really flowed, so the comparison is not vacuous
    wa = load_file(str(tmp_path / "ddp" / "stage1" / "last" / "model.safetensors"))
    wb = load_file(str(tmp_path / "single" / "stage1" / "last" / "model.safetensors"))
    assert wa.keys() == wb.keys()


def test_ema_warm_up_forgets_the_initialisation(tmp_path):
    from navwm.model.config import preset
    from navwm.model.navwm import NavWM

    train_main(_args(tmp_path / "r", "--steps", "20"))  # ema_decay 0.999: without warm-up ~98% init
    torch.manual_seed(0)
    init = NavWM(preset("tiny")).state_dict()
    live = load_file(str(tmp_path / "r" / "stage1" / "last" / "model.safetensors"))
    ema = load_file(str(tmp_path / "r" / "stage1" / "final" / "model.safetensors"))
    k = next(k for k in live if k.startswith("world_model.blocks.0.attn") and live[k].ndim == 2)
    d_live, d_init = (ema[k] - live[k]).norm(), (ema[k] - init[k]).norm()
    assert d_live < 0.5 * d_init, (float(d_live), float(d_init))


def test_snapshot_exports_the_ema_weights_of_that_step(tmp_path):
    """--snapshot-at n writes <run>/step<n>: the same weights a run stopped at n would export."""
    train_main(_args(tmp_path / "snap", "--snapshot-at", "3", "--stop-after", "3"))
    snap = tmp_path / "snap" / "stage1" / "step3"
    assert (snap / "model.safetensors").is_file() and not (tmp_path / "snap" / "stage1" / "final").exists()
    train_main(_args(tmp_path / "snap"))  # resumes to the end; the snapshot stays what it was at step 3
    ema3 = load_file(str(tmp_path / "snap" / "stage1" / "step3" / "model.safetensors"))
    final = load_file(str(tmp_path / "snap" / "stage1" / "final" / "model.safetensors"))
    assert any(not torch.equal(ema3[k], final[k]) for k in final)
    with pytest.raises(ValueError, match="snapshot_at"):
        train_main(_args(tmp_path / "bad", "--snapshot-at", "7"))
