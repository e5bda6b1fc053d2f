"""scripts/lib/once.sh: each piece of scripts/eval-report runs once per evaluation folder, even when two
eval-report calls over that folder reach it together (no evaluation runs here: a shell command stands in)."""

import subprocess
from pathlib import Path

ONCE = Path(__file__).resolve().parents[1] / "scripts" / "lib" / "once.sh"


def _once(out: Path, name: str, cmd: str) -> subprocess.Popen:
    script = f'set -euo pipefail; OUT="{out}"; . "{ONCE}"; once {name} bash -c "{cmd}"'
    return subprocess.Popen(["bash", "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_callers_run_a_piece_once_and_the_second_finds_its_marker(tmp_path):
    out, runs = tmp_path / "eval", tmp_path / "runs.txt"
    cmd = f"echo run >> {runs}; sleep 1"
    a, b = _once(out, "piece", cmd), _once(out, "piece", cmd)
    outs = [p.communicate(timeout=30) for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, outs
    assert runs.read_text().splitlines() == ["run"]
    assert sum("piece done before, skipped" in o for o, _ in outs) == 1
    assert (out / ".done" / "piece").is_file() and not (out / ".done" / "piece.tmp").exists()
    # A later call skips it; another piece runs.
    c = _once(out, "other", f"echo other >> {runs}")
    c.communicate(timeout=30)
    assert runs.read_text().splitlines() == ["run", "other"]


def test_a_failed_piece_leaves_no_marker_and_fails_the_caller(tmp_path):
    out = tmp_path / "eval"
    p = _once(out, "broken", "exit 3")
    p.communicate(timeout=30)
    assert p.returncode != 0
    assert not (out / ".done" / "broken").exists()


def test_keep_save_runs_after_a_piece_that_ran_not_after_a_skipped_one(tmp_path):
    """scripts/eval-report's keep_save (KEEP) commits what a finished piece wrote; a skipped piece adds nothing."""
    out, saves = tmp_path / "eval", tmp_path / "saves.txt"
    script = (f'set -euo pipefail; OUT="{out}"; keep_save() {{ echo save >> {saves}; }}; . "{ONCE}"; '
              'once piece true; once piece true; echo after')
    res = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0 and res.stdout.strip().endswith("after"), res.stderr
    assert saves.read_text().splitlines() == ["save"]
