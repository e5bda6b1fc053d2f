"""Training survives a kill -9 at every step of a checkpoint save (issue 17).

A driver subprocess imports the trainer once, records every file-system step of a short run (file
writes, fsyncs, renames, removals, metric appends), then forks one child per kill point; the child
trains from scratch and SIGKILLs itself just before that step (or in the middle of a metrics append).
Each killed run is then resumed here and must end exactly as an uninterrupted run: resumed at the
newest committed checkpoint (never silently at 0), metrics rows 1..6 once each, no hidden folders
left, the step-4 snapshot present, final weights bit-identical.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from navwm.io import atomic_directory, recover_directory
from navwm.train import trainer
from navwm.train.cli import train_main

ROOT = Path(__file__).resolve().parents[1]
STEPS, CKPT_EVERY, SNAPSHOT = 6, 2, 4


def _args(run: Path) -> list[str]:
    return ["--preset", "tiny", "--out", str(run), "--data", "synthetic:24", "--steps", str(STEPS), "--batch", "4",
            "--log-every", "1", "--ckpt-every", str(CKPT_EVERY), "--snapshot-at", str(SNAPSHOT), "--threads", "1"]  # fmt: skip


# The driver: `python -c DRIVER <args json> <kills json> <out dir>`. kills: [[event index, "before" |
# "partial"], ...]; index -1 = no kill, and the child writes the event trace to <out>/trace.json.
DRIVER = r"""
import json, os, pathlib, shutil, signal, sys, tempfile
os.environ["OMP_NUM_THREADS"] = "1"
import torch
torch.set_num_threads(1)
import navwm.model.navwm as mn
from navwm.train import cli, trainer

args, kills, out = json.loads(sys.argv[1]), json.loads(sys.argv[2]), pathlib.Path(sys.argv[3])

def child(kill_at, mode, run):
    trace, phase = [], ["start"]

    def event(name, detail=""):
        trace.append([phase[0], name, detail])
        if len(trace) - 1 == kill_at and mode == "before":
            os.kill(os.getpid(), signal.SIGKILL)

    def wrap(owner, attr, describe=lambda *a, **k: ""):
        fn = getattr(owner, attr)
        def wrapped(*a, **k):
            event(attr, describe(*a, **k))
            return fn(*a, **k)
        setattr(owner, attr, wrapped)

    wrap(os, "replace", lambda src, dst: os.path.basename(dst))
    wrap(shutil, "rmtree", lambda p, *a, **k: os.path.basename(p))
    wrap(os, "fsync")
    wrap(tempfile, "mkdtemp")
    wrap(trainer, "save_file", lambda st, f, *a, **k: os.path.basename(f))
    wrap(mn, "save_file", lambda st, f, *a, **k: os.path.basename(f))
    wrap(torch, "save", lambda o, f, *a, **k: os.path.basename(str(f)))
    wrap(pathlib.Path, "write_text", lambda p, *a, **k: p.name)

    def phased(attr, label):
        fn = getattr(trainer.Trainer, attr)
        def wrapped(self, *a, **k):
            outer, phase[0] = phase[0], f"{label(*a)}@{self.step}"
            try:
                return fn(self, *a, **k)
            finally:
                phase[0] = outer
        setattr(trainer.Trainer, attr, wrapped)

    phased("save_last", lambda: "last")
    phased("export", lambda name="final": name)

    write_metrics = trainer.Trainer._write_metrics
    def metrics(self, rows):
        phase[0] = f"metrics@{self.step}"
        event("metrics")
        if len(trace) - 1 == kill_at and mode == "partial":  # die half-way through the append
            write_metrics(self, rows)
            p = self._metrics_path()
            text = p.read_bytes()
            p.write_bytes(text[: len(text) - len(text.splitlines(keepends=True)[-1]) // 2])
            os.kill(os.getpid(), signal.SIGKILL)
        write_metrics(self, rows)
        phase[0] = "loop"
    trainer.Trainer._write_metrics = metrics

    cli.train_main([*args, "--out", str(run)])
    (out / "trace.json").write_text(json.dumps(trace))

for i, (kill_at, mode) in enumerate(kills):
    pid = os.fork()
    if pid == 0:
        try:
            child(kill_at, mode, out / f"run{i}")
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    died = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    print(json.dumps({"run": i, "killed": died}), flush=True)
"""


def _drive(tmp: Path, kills: list[tuple[int, str]]) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    base = _args(tmp)
    i = base.index("--out")
    del base[i : i + 2]
    r = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(base), json.dumps(kills), str(tmp)], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]


def _expected_resume(trace: list, k: int) -> int:
    """The step a run killed just before event k must resume at: the newest checkpoint committed
    (renamed to .last.new) before that event."""
    done = [int(ph.split("@")[1]) for ph, name, detail in trace[:k] if ph.startswith("last@") and name == "replace" and detail == ".last.new"]
    return max(done, default=0)


def _metric_steps(run: Path) -> list[int]:
    with (run / "stage1" / "metrics_stage1.csv").open() as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def test_atomic_directory_recovers_every_interrupted_state(tmp_path):
    final = tmp_path / "last"

    def writer(tag):
        return lambda d: (d / "f").write_text(tag)

    atomic_directory(final, writer("a"))
    # Killed between the renames: the old folder is .old, the committed new one .new, no `final`.
    os.replace(final, tmp_path / ".last.old")
    (tmp_path / ".last.new").mkdir()
    (tmp_path / ".last.new" / "f").write_text("b")
    (tmp_path / ".last.tmp-x").mkdir()
    lines = recover_directory(final)
    assert (final / "f").read_text() == "b" and sorted(p.name for p in tmp_path.iterdir()) == ["last"] and len(lines) == 2
    # An .old beside a complete `final` (killed before its removal) just goes; a lone .old comes back.
    (tmp_path / ".last.old").mkdir()
    recover_directory(final)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last"]
    os.replace(final, tmp_path / ".last.old")
    recover_directory(final)
    assert (final / "f").read_text() == "b"
    with pytest.raises(ZeroDivisionError):  # an error inside write leaves the old folder alone
        atomic_directory(final, lambda d: 1 / 0)
    assert (final / "f").read_text() == "b" and sorted(p.name for p in tmp_path.iterdir()) == ["last"]


def test_incomplete_checkpoint_is_an_error_not_a_restart(tmp_path):
    run = tmp_path / "r"
    train_main([*_args(run), "--stop-after", "2"])
    (run / "stage1" / "last" / "state.pt").unlink()
    with pytest.raises(RuntimeError, match="incomplete checkpoint"):
        train_main(_args(run))


@pytest.mark.slow
def test_kill_at_every_step_of_the_checkpoint_save_resumes_bit_identically(tmp_path, monkeypatch):
    ref = tmp_path / "ref"
    train_main(_args(ref))
    ref_final = load_file(str(ref / "stage1" / "final" / "model.safetensors"))
    ref_snap = load_file(str(ref / "stage1" / f"step{SNAPSHOT}" / "model.safetensors"))

    (traced,) = _drive(tmp_path / "trace", [(-1, "before")])
    trace = json.loads((tmp_path / "trace" / "trace.json").read_text())
    assert not traced["killed"] and _metric_steps(tmp_path / "trace" / "run0") == list(range(1, STEPS + 1))
    # Every event of a save into an existing last/ (step 4, with its snapshot and metrics append),
    # of the first save (no last/ yet) and of the final export; plus a half-written metrics row.
    phases = {"last@2", f"step{SNAPSHOT}@{SNAPSHOT}", f"metrics@{SNAPSHOT}", f"last@{SNAPSHOT}", f"final@{STEPS}"}
    # fsyncs between the file writes and the commit rename leave the same state as the rename's own
    # kill point: only the first fsync of a phase is a kill point of its own.
    first_sync: dict[str, int] = {}
    for k, (ph, name, _) in enumerate(trace):
        if name == "fsync":
            first_sync.setdefault(ph, k)
    points = [(k, "before") for k, (ph, name, _) in enumerate(trace) if ph in phases and (name != "fsync" or first_sync.get(ph) == k)]
    points += [(k, "partial") for k, (ph, name, _) in enumerate(trace) if name == "metrics" and ph == f"metrics@{SNAPSHOT}"]
    names = {(trace[k][0], trace[k][1], trace[k][2]) for k, _ in points}
    assert ("last@4", "replace", "last") in names and ("last@4", "replace", ".last.old") in names  # both renames of the swap
    killed = tmp_path / "killed"
    results = _drive(killed, points)
    assert len(results) == len(points) and all(r["killed"] for r in results)

    resumed_at: list[int] = []
    resume = trainer.Trainer._resume

    def spy(self):
        resume(self)
        resumed_at.append(self.step)

    monkeypatch.setattr(trainer.Trainer, "_resume", spy)
    for i, (k, mode) in enumerate(points):
        run = killed / f"run{i}"
        where = f"kill {mode} event {k} {trace[k]}"
        train_main(_args(run))
        assert resumed_at[-1] == _expected_resume(trace, k), where
        assert _metric_steps(run) == list(range(1, STEPS + 1)), where
        assert not [p.name for p in (run / "stage1").iterdir() if p.name.startswith(".")], where
        assert torch.load(run / "stage1" / "last" / "state.pt", weights_only=True)["step"] == STEPS, where
        final = load_file(str(run / "stage1" / "final" / "model.safetensors"))
        snap = load_file(str(run / "stage1" / f"step{SNAPSHOT}" / "model.safetensors"))
        assert final.keys() == ref_final.keys() and all(torch.equal(final[n], ref_final[n]) for n in final), where
        assert all(torch.equal(snap[n], ref_snap[n]) for n in snap), where
    assert len(points) >= 30 and max(resumed_at) == STEPS and min(resumed_at) == 0 and SNAPSHOT in resumed_at
    print(f"kill points tried: {len(points)}, all resumed bit-identically")
