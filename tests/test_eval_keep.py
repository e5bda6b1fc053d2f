"""scripts/eval-keep: the small results of a multi-session evaluation, kept in git piece by piece and
restored into a fresh run folder (no evaluation runs here: crafted folders)."""

import os
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "eval-keep"


def _run(cmd: str, out: Path, keep: Path, cwd: Path | None = None, commit: bool = False) -> subprocess.CompletedProcess:
    env = dict(os.environ, KEEP=str(keep), COMMIT="1" if commit else "0")
    return subprocess.run([str(SCRIPT), cmd, str(out)], env=env, capture_output=True, text=True, timeout=60, cwd=cwd)


def _finished(out: Path, *pieces: str) -> None:
    (out / "rollouts").mkdir(parents=True, exist_ok=True)
    (out / "predictions").mkdir(exist_ok=True)
    (out / ".done").mkdir(exist_ok=True)
    for p in pieces:
        (out / ".done" / p).write_text("2026-12-24T01:00:00\n")
    (out / "rollouts" / "navwm__main__closed_loop__foresight__foresight.json").write_text('{"episodes": []}')
    (out / "checkpoints.json").write_text('{"checkpoints": {}}')
    (out / "predictions" / "navwm.npz").write_bytes(b"frames" * 1000)


def test_save_keeps_the_small_files_and_markers_restore_fills_a_fresh_folder(tmp_path):
    out, keep = tmp_path / "eval", tmp_path / "keep"
    _finished(out, "expert", "navwm_foresight", "navwm_offline", "offline_vint", "figures", "cost_navwm")
    res = _run("save", out, keep)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (keep / ".done").iterdir()) == ["cost_navwm", "expert", "navwm_foresight"]  # no predictions, no pictures
    assert (keep / "rollouts" / "navwm__main__closed_loop__foresight__foresight.json").is_file() and (keep / "checkpoints.json").is_file()
    assert not (keep / "predictions").exists()
    fresh = tmp_path / "fresh"
    res = _run("restore", fresh, keep)
    assert res.returncode == 0, res.stderr
    assert "restored 2 files and 3 finished pieces" in res.stdout
    assert sorted(p.name for p in (fresh / ".done").iterdir()) == ["cost_navwm", "expert", "navwm_foresight"]
    # What a folder already has is never overwritten.
    (fresh / "checkpoints.json").write_text("newer")
    assert "restored 0 files and 0 finished pieces" in _run("restore", fresh, keep).stdout
    assert (fresh / "checkpoints.json").read_text() == "newer"


def test_save_commits_only_the_keep_folder(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    git = lambda *a: subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *a], cwd=repo, check=True, capture_output=True, text=True)  # noqa: E731
    git("init", "-q")
    (repo / "other.txt").write_text("not staged")
    git("add", "other.txt")
    out = repo / "runs" / "eval"
    _finished(out, "expert")
    env = dict(os.environ, KEEP="kept", GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    # the script works from its own repository root: run a copy placed in the temporary repository
    (repo / "scripts").mkdir()
    (repo / "scripts" / "eval-keep").write_text(SCRIPT.read_text())
    (repo / "scripts" / "eval-keep").chmod(0o755)
    res = subprocess.run([str(repo / "scripts" / "eval-keep"), "save", "runs/eval"], env=env, capture_output=True, text=True, timeout=60, cwd=repo)
    assert res.returncode == 0, res.stderr
    assert "committed: kept: evaluation results kept (expert;" in res.stdout
    files = git("show", "--name-only", "--format=", "HEAD").stdout.split()
    assert files and all(f.startswith("kept/") for f in files)
    assert "other.txt" in git("diff", "--cached", "--name-only").stdout  # the rest of the index untouched
    # nothing new: no empty commit
    res = subprocess.run([str(repo / "scripts" / "eval-keep"), "save", "runs/eval"], env=env, capture_output=True, text=True, timeout=60, cwd=repo)
    assert res.returncode == 0 and "committed" not in res.stdout


def test_bad_use_names_what_is_wrong(tmp_path):
    assert _run("save", tmp_path / "missing", tmp_path / "keep").returncode == 2
    assert "no evaluation folder" in _run("save", tmp_path / "missing", tmp_path / "keep").stderr
    res = _run("restore", tmp_path / "x", tmp_path / "nothing")
    assert res.returncode == 0 and "nothing kept" in res.stdout
    assert _run("load", tmp_path, tmp_path).returncode == 2
