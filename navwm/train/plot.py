"""Loss curves from a run's metrics CSV: `navwm-plot-metrics <run>/stage1 [--out loss.png]`.

Plots every task loss (visual, action, reason and their parts) on a log scale and the learned
log-variances s_k of the uncertainty weighting (eq. 8) beside them.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

LOSS_KEYS = ("total", "visual", "action", "reason", "anchor", "traj", "depth_si", "semantic", "recon", "kl")


def read_metrics(path: str | Path) -> dict[str, list[float]]:
    """Columns of a metrics CSV as float lists (empty cells dropped per column, step kept aligned)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no metrics rows")
    cols: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        step = float(r["step"])
        for k, v in r.items():
            if k != "step" and v not in ("", None):
                cols.setdefault(k, []).append((step, float(v)))
    return cols


def plot_metrics(csv_path: str | Path, out: str | Path, title: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = read_metrics(csv_path)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    for k in LOSS_KEYS:
        if k in cols:
            s, v = zip(*cols[k])
            ax1.plot(s, v, label=k, lw=1.2)
    ax1.set_yscale("symlog", linthresh=1e-2)
    ax1.set_xlabel("step")
    ax1.set_title("losses")
    ax1.legend(fontsize=7, ncol=2)
    for k in sorted(c for c in cols if c.startswith("log_var/")):
        s, v = zip(*cols[k])
        ax2.plot(s, v, label=k.split("/", 1)[1])
    ax2.set_xlabel("step")
    ax2.set_title("uncertainty log-variances $s_k$ (eq. 8)")
    if any(c.startswith("log_var/") for c in cols):
        ax2.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-plot-metrics", description=__doc__.splitlines()[0])
    p.add_argument("run", help="a stage folder (<run>/stage1) or a metrics CSV")
    p.add_argument("--out", default=None, help="PNG path (default: beside the CSV)")
    p.add_argument("--title", default=None)
    a = p.parse_args(argv)
    src = Path(a.run)
    if src.is_dir():
        found = sorted(src.glob("metrics_stage*.csv"))
        if not found:
            raise SystemExit(f"navwm-plot-metrics: no metrics_stage*.csv in {src}")
        src = found[0]
    out = plot_metrics(src, a.out or src.with_suffix(".png"), a.title)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
