"""Bench of the NavWM Explorer (issues 6, 15): click on "Plan" -> the chosen candidate's frames sent to
the browser, -> all K x N imagined frames sent, and teleop frames per second. Targets (issue 15): chosen
first <= 200 ms, all frames <= 400 ms, teleop >= 25 frames/s.

    python bench/app.py [--checkpoint checkpoints/navwm] [--data data/benchmark] [--runs 5] [--teleop 20]

Without a checkpoint folder it builds the tiny untrained one (and a tiny benchmark) in a temp folder
and says so: then the numbers measure the app's overhead, not a trained model. "sent" is measured in
the server (the click handler's start -> the last image queued and flushed to the websocket); "received"
is when a headless websocket client (what a tab's socket is) got the last message of that plan;
"chosen" is the server's time from the click to the chosen candidate's frames flushed to the websocket
(navwm.explore.decide hands them over before the other candidates are decoded). The app runs at its
defaults (all cores but one, bfloat16 where the CPU supports it); --precision / --threads override them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.main import AppConfig, ExplorerApp  # noqa: E402
from app.testing import HeadlessClient, free_port, make_tiny_benchmark, make_tiny_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--teleop", type=int, default=20, help="teleop actions to time")
    p.add_argument("--json", default=None, help="also write the figures here")
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"), help="default: the app's")
    p.add_argument("--threads", type=int, default=None, help="default: the app's (all cores but one)")
    a = p.parse_args(argv)
    ckpt, data, note = Path(a.checkpoint), Path(a.data), ""
    tmp = Path(tempfile.mkdtemp(prefix="navwm_bench_app_"))
    if not (ckpt / "config.json").is_file():
        ckpt, note = make_tiny_checkpoint(tmp / "ckpt"), f"{a.checkpoint} missing: tiny untrained checkpoint"
    if not (data / "data_config.yaml").is_file():
        data, note = make_tiny_benchmark(tmp / "bench"), note + "; tiny benchmark"
    extra = {k: v for k, v in (("precision", a.precision), ("threads", a.threads)) if v is not None}
    cfg = AppConfig(port=free_port(), checkpoint=ckpt, data=data, generate_missing=False, **extra)
    app = ExplorerApp(cfg)
    client = HeadlessClient(app.url)
    try:
        (s,) = app.wait_for_sessions(1, timeout=120)
        s.worker.wait_idle(120)
        s.tabs.plan.auto_cb.value = False
        sent, received, chosen = [], [], []
        for i in range(a.runs):
            s.tabs.plan.seed_num.value = i + 1
            t0 = time.perf_counter()
            n0 = s.tabs.plan.plan_count
            s.tabs.plan.plan_btn.value = False  # the click
            s.worker.wait_idle(120)
            assert s.tabs.plan.plan_count == n0 + 1
            time.sleep(0.3)  # let the socket drain
            sent.append(s.tabs.plan.last_plan_ms["sent"])
            chosen.append(s.tabs.plan.last_plan_ms.get("chosen_sent", float("nan")))
            received.append(1e3 * (client.last_message_time - t0))
        k, n = s.plan.candidates.shape[:2]
        s.tabs.teleop.request("reset")
        t0 = time.perf_counter()
        for _ in range(a.teleop):
            s.tabs.teleop.request("forward")
            s.worker.wait_idle(60)
        fps = a.teleop / (time.perf_counter() - t0)
        fig = {
            "checkpoint": str(ckpt), "note": note, "K": int(k), "N": int(n), "runs": a.runs,
            "precision": cfg.precision, "threads": cfg.threads,
            "plan_click_to_chosen_sent_ms_median": float(np.median(chosen)), "plan_chosen_sent_ms_all": [round(x, 1) for x in chosen],
            "plan_click_to_sent_ms_median": float(np.median(sent)), "plan_click_to_received_ms_median": float(np.median(received)),
            "plan_sent_ms_all": [round(x, 1) for x in sent], "teleop_frames_per_s": fps,
            "targets": {"chosen_ms": 200, "all_ms": 400, "teleop_fps": 25},
        }  # fmt: skip
        print(json.dumps(fig, indent=1))
        if a.json:
            Path(a.json).write_text(json.dumps(fig, indent=1))
    finally:
        client.close()
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
