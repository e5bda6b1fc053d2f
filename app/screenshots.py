"""Screenshots of each view of the NavWM Explorer for the README (docs/app_*.png), taken in headless Chromium.

    python -m app.screenshots [--checkpoint checkpoints/navwm] [--data data/benchmark] [--out docs]
                              [--dataset navwm_office] [--timestep 10]

Without the checkpoint folder a tiny untrained checkpoint is used (the imagined frames are then
noise; rerun once the shipped checkpoint exists). Needs /usr/bin/chromium (scripts/setup --test).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

VIEWPORT = {"width": 1500, "height": 950}
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]  # fmt: skip


def take(checkpoint: Path, data: Path, out: Path, chromium: str = "/usr/bin/chromium",
         dataset: str | None = None, timestep: int = 0) -> list[Path]:
    from playwright.sync_api import sync_playwright

    from app.main import AppConfig, ExplorerApp
    from app.testing import free_port

    out.mkdir(parents=True, exist_ok=True)
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=checkpoint, data=data, generate_missing=False))
    shots: list[Path] = []
    try:
        with sync_playwright() as pw:
            b = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            page = b.new_page(viewport=VIEWPORT)
            page.goto(app.url)
            (s,) = app.wait_for_sessions(1, timeout=120)
            s.worker.wait_idle(120)
            if dataset is not None:
                if dataset not in s.tabs.observe.dataset_dd.options:
                    raise SystemExit(f"app.screenshots: no dataset {dataset!r} in {data} (have {list(s.tabs.observe.dataset_dd.options)})")
                s.tabs.observe.dataset_dd.value = dataset
                s.worker.wait_idle(120)
            if timestep:
                s.tabs.observe.t_slider.value = min(timestep, s.tabs.observe.t_slider.max)
                s.worker.wait_idle(120)

            def shot(name: str, settle: float = 2.5) -> None:
                s.worker.wait_idle(120)
                time.sleep(settle)  # software WebGL needs a moment to draw the new nodes
                for close in page.locator("button.mantine-Notification-closeButton, .mantine-Notification-root button").all():
                    try:
                        close.click(timeout=500)
                    except Exception:
                        pass
                p = out / f"app_{name}.png"
                page.screenshot(path=str(p))
                shots.append(p)

            shot("observe")
            page.get_by_role("tab", name="Plan").click()
            s.tabs.plan.frustums_cb.value = True
            page.get_by_role("button", name="Plan", exact=True).click()
            shot("plan")
            page.get_by_text("Candidate", exact=True).first.scroll_into_view_if_needed()
            shot("candidate", 1.0)
            page.get_by_role("tab", name="Rollout").click()
            s.tabs.rollout.ro_mode.value = "closed loop (simulator)"
            for _ in range(4):
                s.tabs.rollout.request("step")
                s.worker.wait_idle(120)
            shot("rollout")
            page.get_by_role("tab", name="Teleop").click()
            page.mouse.click(300, 500)
            for key in "iiijjiilli":
                page.keyboard.press(key)
                s.worker.wait_idle(60)
            shot("teleop")
            b.close()
    finally:
        app.stop()
    return shots


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--out", default="docs")
    p.add_argument("--dataset", default="navwm_office", help="the dataset (scene family) shown; 'first' keeps the app's first one")
    p.add_argument("--timestep", type=int, default=10, help="the observation's frame index in the first test trajectory")
    a = p.parse_args(argv)
    ckpt = Path(a.checkpoint)
    if not (ckpt / "config.json").is_file():
        from app.testing import make_tiny_checkpoint

        ckpt = make_tiny_checkpoint(Path(tempfile.mkdtemp(prefix="navwm_shots_")) / "ckpt")
        print(f"app.screenshots: {a.checkpoint} missing: using a tiny untrained checkpoint (imagined frames are noise)")
    dataset = None if a.dataset == "first" else a.dataset
    for path in take(ckpt, Path(a.data), Path(a.out), dataset=dataset, timestep=a.timestep):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
