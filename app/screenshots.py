"""Screenshots of the NavWM Explorer's views for the README (docs/app_*.png), taken in headless Chromium.

    python -m app.screenshots [--checkpoint checkpoints/navwm] [--data data/benchmark] [--out docs]
                              [--dataset navwm_office] [--timestep 10] [--compare checkpoints/navwm_no_reasoning]

The views (issue 16): the first view (chase camera, first-person view docked left, controls docked
right), the Plan tab with the first-person view "large" (imagined frames upscaled nearest, readable),
the candidate inspector, a closed-loop rollout, teleop, and two checkpoints compared. Pictures are
written as palette PNGs (256 colours, no dithering) to stay well under 500 kB. Without the
checkpoint folder a tiny checkpoint is used (untrained: the imagined frames are noise; rerun once
the shipped checkpoint exists). Needs /usr/bin/chromium (scripts/setup --test).
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from pathlib import Path

VIEWPORT = {"width": 1600, "height": 940}
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]  # fmt: skip
# viser's client warns about software WebGL (always so in headless Chromium): click the nearest
# button around that text (its close button) so the warning does not cover the 3D view.
CLOSE_WEBGL_WARNING = """() => {
  for (const el of document.querySelectorAll("body *")) {
    if (el.childElementCount === 0 && el.textContent.includes("Software WebGL")) {
      for (let p = el, i = 0; p && i < 6; p = p.parentElement, i++) {
        const b = p.querySelector("button");
        if (b) { b.click(); return true; }
      }
    }
  }
  return false;
}"""
WAIT_S = 600.0  # the shipped model on a shared CPU: a plan or a rollout step can take a while


def save_small(png: bytes, path: Path) -> Path:
    """A page screenshot as a 256-colour PNG (UI colours survive; the file is 3-4x smaller)."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
    return path


def take(checkpoint: Path, data: Path, out: Path, chromium: str = "/usr/bin/chromium", dataset: str | None = None,
         timestep: int = 0, compare: Path | None = None) -> list[Path]:  # fmt: skip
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
            page.set_default_timeout(1e3 * WAIT_S)
            page.goto(app.url)
            (s,) = app.wait_for_sessions(1, timeout=WAIT_S)

            def idle() -> None:
                if not s.worker.wait_idle(WAIT_S):
                    raise SystemExit("app.screenshots: the tab did not finish its work in time")

            idle()
            obs = s.tabs.observe
            if dataset is not None:
                if dataset not in obs.dataset_dd.options:
                    raise SystemExit(f"app.screenshots: no dataset {dataset!r} in {data} (have {list(obs.dataset_dd.options)})")
                obs.dataset_dd.value = dataset
                idle()
            if timestep:
                obs.t_slider.value = min(timestep, obs.t_slider.max)
                idle()

            def plan_done() -> None:
                t0 = time.time()
                while s.plan is None or s.plan.frames is None or (s.plan.ready is not None and not s.plan.ready.all()):
                    if time.time() - t0 > WAIT_S:
                        raise SystemExit("app.screenshots: no plan")
                    time.sleep(0.2)
                idle()

            def shot(name: str, settle: float = 3.0) -> None:
                idle()
                time.sleep(settle)  # software WebGL needs a moment to draw the new nodes
                # Notifications (viser's "software WebGL" warning in headless Chromium, the app's own) are closed.
                for close in page.locator('[role="alert"] button, [class*="Notification"] button, [class*="notification"] button').all():
                    try:
                        close.click(timeout=500)
                    except Exception:
                        pass
                page.evaluate(CLOSE_WEBGL_WARNING)
                time.sleep(0.5)
                shots.append(save_small(page.screenshot(), out / f"app_{name}.png"))

            def view_size(size: str) -> None:
                page.get_by_role("button", name=size, exact=True).click()
                idle()

            plan_done()
            shot("observe", 6.0)  # the first view
            page.get_by_role("tab", name="Plan").click()
            view_size("large")  # imagined frames large enough to read
            shot("plan")
            page.get_by_text("Candidate", exact=True).first.scroll_into_view_if_needed()
            shot("candidate", 1.0)
            view_size("small")
            page.get_by_role("tab", name="Rollout").click()
            s.tabs.rollout.ro_mode.value = "closed loop (simulator)"
            idle()
            for _ in range(4):
                s.tabs.rollout.request("step")
                idle()
            shot("rollout")
            s.tabs.rollout.request("reset")
            page.get_by_role("tab", name="Teleop").click()
            page.mouse.click(VIEWPORT["width"] // 2, VIEWPORT["height"] - 60)  # focus the page, not an input
            for key in "iiijjiilli":
                page.keyboard.press(key)
                idle()
            shot("teleop")
            if compare is not None:
                s.tabs.teleop.request("reset")
                m = s.tabs.models
                page.get_by_role("tab", name="Models").click()
                match = [o for o in m.other_dd.options if Path(o).resolve() == compare.resolve()]
                if not match:
                    raise SystemExit(f"app.screenshots: {compare} is not among the checkpoints offered ({list(m.other_dd.options)})")
                m.other_dd.value = match[0]
                idle()
                page.get_by_role("button", name="Compare", exact=True).click()
                t0 = time.time()
                while m.compare_view is None:
                    if time.time() - t0 > WAIT_S:
                        raise SystemExit("app.screenshots: no comparison")
                    time.sleep(0.2)
                shot("compare")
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
    p.add_argument("--compare", default="checkpoints/navwm_no_reasoning", help="the checkpoint compared in app_compare.png ('' for none)")
    a = p.parse_args(argv)
    ckpt = Path(a.checkpoint)
    compare = Path(a.compare) if a.compare else None
    if not (ckpt / "config.json").is_file():
        from app.testing import make_tiny_checkpoint

        root = Path(tempfile.mkdtemp(prefix="navwm_shots_"))
        ckpt = make_tiny_checkpoint(root / "ckpt", reach_anchors=True)
        compare = make_tiny_checkpoint(root / "ckpt_seed1", seed=1, reach_anchors=True) if compare is not None else None
        print(f"app.screenshots: {a.checkpoint} missing: using a tiny untrained checkpoint (imagined frames are noise)")
    elif compare is not None and not (compare / "config.json").is_file():
        raise SystemExit(f"app.screenshots: --compare {compare}: no config.json")
    dataset = None if a.dataset == "first" else a.dataset
    for path in take(ckpt, Path(a.data), Path(a.out), dataset=dataset, timestep=a.timestep, compare=compare):
        print(path, f"{path.stat().st_size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
