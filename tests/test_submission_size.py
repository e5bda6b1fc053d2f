"""scripts/submission-size: a submission's packed size and its diffs (old + new sizes of every changed
file, per commit), on a crafted repository."""

import os
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "submission-size"


def _git(repo: Path, *args: str) -> str:
    env = dict(os.environ, GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    return subprocess.run(["git", *args], cwd=repo, env=env, check=True, capture_output=True, text=True).stdout.strip()


def _size(repo: Path, *args: str) -> subprocess.CompletedProcess:
    (repo / "scripts").mkdir(exist_ok=True)
    copy = repo / "scripts" / "submission-size"
    copy.write_text(SCRIPT.read_text())
    copy.chmod(0o755)
    return subprocess.run([str(copy), *args], cwd=repo, capture_output=True, text=True, timeout=60)


def test_a_moved_checkpoint_counts_its_old_and_new_blobs(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "ckpt").mkdir()
    (repo / "ckpt" / "w.bin").write_bytes(os.urandom(300_000))
    (repo / ".gitignore").write_text("scripts/\n")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "base")
    base = _git(repo, "rev-parse", "HEAD")
    (repo / "ckpt" / "w.bin").write_bytes(os.urandom(200_000))  # modified: 300 kB old + 200 kB new
    _git(repo, "commit", "-q", "-am", "replace")
    _git(repo, "rm", "-q", "ckpt/w.bin")  # removed: 200 kB
    _git(repo, "commit", "-q", "-m", "remove")
    res = _size(repo, base)
    assert res.returncode == 0, res.stderr
    assert "commits " + base + "..HEAD: 2" in res.stdout
    assert "diffs (old + new sizes of changed files): 0.7 MiB" in res.stdout  # 700,000 bytes
    packed_line = next(line for line in res.stdout.splitlines() if line.startswith("packed"))
    assert "0.2 MiB" in packed_line  # the new random blob does not compress
    (repo / "new.bin").write_bytes(os.urandom(1_048_576))
    res = _size(repo, base, "--worktree")
    assert "uncommitted changes, counted the same way: 1.0 MiB more" in res.stdout


def test_a_base_that_is_not_a_commit_is_named(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    res = _size(repo, "nosuchbase")
    assert res.returncode == 2 and "'nosuchbase' is not a commit" in res.stderr
    (repo / "f.txt").write_text("x")
    _git(repo, "add", "f.txt")
    _git(repo, "commit", "-q", "-m", "one")
    res = _size(repo, "HEAD", "--worktre")
    assert res.returncode == 2 and "usage: scripts/submission-size BASE [--worktree] (got: HEAD --worktre)" in res.stderr
