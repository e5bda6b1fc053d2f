"""The NavWM Explorer in headless Chromium (issue 6), driven by Playwright.

The page connects, the 3D canvas draws the scene, a click on the GUI's Plan button reaches the
server and the foresight images change, a hotkey steers the teleop, and two pages keep separate
state. Real robot data without a scene (issue 7) draws a ground plane and shows why the
simulator-only features are off. These tests need the Debian `chromium` package (scripts/setup --test installs it): without
it they FAIL with that message, they never skip.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from app.main import AppConfig, ExplorerApp
from app.state import GROUND_RGB
from app.testing import free_port, make_tiny_benchmark, make_tiny_checkpoint, make_upstream_folder

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]  # fmt: skip
VIEWPORT = {"width": 1100, "height": 700}  # software WebGL: keep the canvas small


def wait_until(cond, timeout: float = 60.0, what: str = "condition") -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).is_file() and shutil.which("chromium") is None:
        pytest.fail(f"{CHROMIUM} not found: install the Debian chromium package (scripts/setup --test does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("app_browser")
    # Candidates that reach their anchors (~1 m ahead): an untrained head's are ~0 m, invisible in 3D.
    ckpt = make_tiny_checkpoint(d / "ckpt", reach_anchors=True)
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=ckpt, data=make_tiny_benchmark(d / "bench")))
    yield app
    app.stop()


def open_page(browser, app, n_expected: int, timeout: float = 180.0):
    """A new page on `app` and its session (the `n_expected`-th). The waits are long: software WebGL
    on a loaded 2-core machine takes tens of seconds to lay out a second page beside a first."""
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(1e3 * timeout)
    page.goto(app.url, timeout=1e3 * timeout)
    sessions = app.wait_for_sessions(n_expected, timeout=timeout)
    session = max(sessions, key=lambda s: s.client.client_id)  # the newest tab
    assert session.worker.wait_idle(timeout)
    page.get_by_role("tab", name="Observe").wait_for(timeout=1e3 * timeout)
    return page, session


def png_pixels(png: bytes) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def canvas_pixels(page) -> np.ndarray:
    """What the page shows over the 3D canvas (RGB). A clip of the page screenshot rather than an
    element screenshot, which waits for the canvas to be "stable" and timed out on a busy machine."""
    box = page.locator("canvas").first.bounding_box()
    return png_pixels(page.screenshot(clip=box))


def test_page_connects_and_canvas_draws_the_scene(browser, server):
    page, s = open_page(browser, server, 1)
    try:
        assert "/world/mesh" in s.client.scene._handle_from_node_name
        # The scene fills the left part of the view (the control panel floats on the right).
        def drawn() -> bool:
            img = canvas_pixels(page)
            region = img[150:650, 50:650].reshape(-1, 3).astype(int)
            non_bg = (np.abs(region - region[0]).sum(1) > 30).mean()
            return region.std() > 20 and non_bg > 0.2

        wait_until(drawn, 30, "the 3D canvas to show the scene mesh")
    finally:
        page.close()


def test_plan_click_reaches_server_and_changes_foresight(browser, server):
    page, s = open_page(browser, server, 1)
    try:
        page.get_by_role("tab", name="Plan").click()
        before_count = s.tabs.plan.plan_count
        before_img = s.tabs.plan.foresight_img.image.copy()
        srcs_before = page.eval_on_selector_all("img", "els => els.map(e => e.src)")
        # A new seed makes the world model imagine different frames.
        seed = page.get_by_label("Sampling seed")
        seed.fill("7")
        seed.press("Enter")
        page.get_by_role("button", name="Plan", exact=True).click()
        wait_until(lambda: s.tabs.plan.plan_count >= before_count + 1 and int(s.tabs.plan.seed_num.value) == 7 and not s.worker.busy, 60, "the plan to finish")
        assert s.tabs.plan.last_plan_ms["sent"] > 0
        assert not np.array_equal(before_img, s.tabs.plan.foresight_img.image)
        wait_until(lambda: page.eval_on_selector_all("img", "els => els.map(e => e.src)") != srcs_before, 30,
                   "the foresight image in the page to change")  # fmt: skip
    finally:
        page.close()


def test_hotkey_steers_the_teleop(browser, server):
    page, s = open_page(browser, server, 1)
    try:
        page.get_by_role("tab", name="Teleop").click()
        page.mouse.click(300, 450)  # focus the page, not an input
        for k in (1, 2):
            page.keyboard.press("i")
            # Wait for this step to land before the next key: a key that arrives while the last one is
            # still queued replaces it (the worker keeps the latest request of a lane), and on a loaded
            # machine "not busy" could be read before the key's job was even submitted.
            wait_until(lambda k=k: s.tabs.teleop.teleop is not None and s.tabs.teleop.teleop_steps >= k, 120, f"teleop step {k} from the I hotkey")
        wait_until(lambda: s.tabs.teleop.teleop_steps == 2, 120, "two teleop steps from the I hotkey")
        assert s.tabs.teleop.teleop.pose[0] > 1.5 and "/teleop/robot" in s.client.scene._handle_from_node_name
        page.keyboard.press("r")
        wait_until(lambda: s.tabs.teleop.teleop is None, 60, "R to reset the teleop to reality")
    finally:
        page.close()


def test_two_pages_keep_separate_state(browser, server):
    # Two pages of software WebGL on a shared 2-core machine: every wait is long (open_page's too),
    # and each step waits for its own effect rather than for a fixed delay.
    p1, s1 = open_page(browser, server, 1)
    p2, s2 = open_page(browser, server, 2)
    try:
        assert s1 is not s2
        p2.get_by_role("tab", name="Teleop").click()
        for attempt in range(3):  # a key pressed while the busy page was still laying out can be lost: press again
            p2.mouse.click(300, 450)
            p2.keyboard.press("i")
            try:
                wait_until(lambda: s2.tabs.teleop.teleop_steps >= 1, 60, "the second page's teleop step")
                break
            except AssertionError:
                if attempt == 2:
                    raise
        assert s1.tabs.teleop.teleop_steps == 0 and s1.tabs.teleop.teleop is None  # the first page did not move
        seed1 = int(s1.tabs.plan.seed_num.value)
        p2.get_by_role("tab", name="Plan").click()
        box = p2.get_by_label("Sampling seed")
        box.fill(str(seed1 + 5))
        box.press("Enter")
        wait_until(lambda: int(s2.tabs.plan.seed_num.value) == seed1 + 5, 120, "the second page's seed")
        assert int(s1.tabs.plan.seed_num.value) == seed1  # GUI values are per tab too
    finally:
        p1.close()
        p2.close()


@pytest.fixture(scope="module")
def real_server(tmp_path_factory):
    """Only real robot data: an upstream-style folder (frames + traj_data.pkl, no scene, no labels)."""
    d = tmp_path_factory.mktemp("app_browser_real")
    up = make_upstream_folder(d / "up", make_tiny_benchmark(d / "bench"), "recon", limit=1, offset=(30.0, 10.0))
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=make_tiny_checkpoint(d / "ckpt"), data=up))
    yield app
    app.stop()


def test_real_robot_data_draws_a_ground_plane_and_says_why(browser, real_server, tmp_path):
    page, s = open_page(browser, real_server, 1)
    try:
        n = s.client.scene._handle_from_node_name
        assert s.obs.world is None and "/world/ground" in n and "/world/mesh" not in n
        # The notice is on the page, not only in the session.
        page.get_by_text("Real robot data: no 3D scene").first.wait_for(timeout=30_000)
        assert page.get_by_text("closed-loop rollout").first.is_visible()
        # The canvas is not blank: most of the view is the (warm grey) ground plane, with the path,
        # robot and candidates on it. An empty viser canvas is neutral white / grey (R == B).
        warm = GROUND_RGB[0] - GROUND_RGB[2]

        def drawn() -> bool:
            # Any clearly warm area proves the plane is drawn (an empty canvas has none). Before the
            # session re-aimed a camera the page had reset, this view stayed blank on a busy machine.
            region = canvas_pixels(page).reshape(-1, 3).astype(int)
            ground = ((region[:, 0] - region[:, 2]) > warm // 3) & ((255 - region).max(1) > 30)
            return ground.mean() > 0.05 and region.std() > 10

        try:  # software WebGL is slow on a loaded machine
            wait_until(drawn, 90, "the 3D canvas to show the ground plane")
        except AssertionError as e:
            page.screenshot(path=str(tmp_path / "page.png"))
            raise AssertionError(f"{e}; the page as it was: {tmp_path / 'page.png'}") from None
    finally:
        page.close()


# ------------------------------------------------------------------------------------ second edition (issue 16)
def scene_region(page) -> np.ndarray:
    """What the user sees of the 3D scene (RGB): the page from the canvas's left edge (right of the
    docked first-person view) to the control panel's left edge (its tab row, less the padding),
    below the top fifth (where viser's "software WebGL" notification sits in headless Chromium)."""
    canvas = page.locator("canvas").first.bounding_box()
    right = min(canvas["x"] + canvas["width"], page.get_by_role("tab", name="Observe").bounding_box()["x"] - 16)
    top = canvas["y"] + 0.2 * canvas["height"]
    clip = {"x": canvas["x"], "y": top, "width": right - canvas["x"], "height": canvas["y"] + canvas["height"] - top}
    return png_pixels(page.screenshot(clip=clip))


def colour_mask(region: np.ndarray, rgb, tol: int = 40) -> np.ndarray:
    return np.abs(region.astype(int) - np.asarray(rgb, int)).max(-1) <= tol


def colour_present(region: np.ndarray, rgb, tol: int = 40, share: float = 0.0005) -> bool:
    return colour_mask(region, rgb, tol).mean() >= share


def hue_mask(region: np.ndarray, rgb, hue_tol: int = 4) -> np.ndarray:
    """Pixels of the hue of `rgb` (within `hue_tol` OpenCV units of 2 degrees), saturated and bright:
    a lit, shaded sphere keeps its hue but not its RGB (the yellow robot renders near (247, 232, 141))."""
    import cv2

    hsv = cv2.cvtColor(region, cv2.COLOR_RGB2HSV).astype(int)  # H in 0..179
    want = int(cv2.cvtColor(np.uint8([[rgb]]), cv2.COLOR_RGB2HSV)[0, 0, 0])
    dh = np.abs(hsv[..., 0] - want)
    return (np.minimum(dh, 180 - dh) <= hue_tol) & (hsv[..., 1] >= 90) & (hsv[..., 2] >= 150)


def test_first_view_shows_the_robot_and_the_candidates(browser, server, tmp_path):
    """The first view frames the robot in the middle of the visible scene, its candidates around
    it: nothing floats over the 3D view (the controls are docked), so the chase camera's look-at is
    the centre of what the user sees."""
    from app.state import CHOSEN_RGB, ROBOT_RGB

    page, s = open_page(browser, server, 1)
    try:
        wait_until(lambda: s.plan is not None and s.plan.chosen is not None, 120, "the first plan")
        # The test checkpoint's candidates have a length a screenshot can show (> 0.5 m).
        assert np.linalg.norm(s.plan.world_xy[s.plan.chosen, -1] - s.obs.pose[:2]) > 0.5
        seen: dict = {}

        def shown() -> bool:
            region = scene_region(page)
            robot = hue_mask(region, ROBOT_RGB)
            cols = np.nonzero(robot)[1]
            seen.update(width=region.shape[1], robot=robot.mean(), chosen=colour_mask(region, CHOSEN_RGB).mean(),
                        robot_x=float(cols.mean() / region.shape[1]) if len(cols) else None)  # fmt: skip
            centred = seen["robot_x"] is not None and 0.25 <= seen["robot_x"] <= 0.75
            return robot.mean() >= 0.0005 and centred and seen["chosen"] >= 0.0005

        try:
            wait_until(shown, 120, "the robot (yellow) in the middle of the visible scene and the chosen candidate (orange-red) beside it")
        except AssertionError as e:
            page.screenshot(path=str(tmp_path / "first.png"))
            raise AssertionError(f"{e}: {seen}; the page: {tmp_path / 'first.png'}") from None
        page.get_by_text("First-person view").first.wait_for(timeout=30_000)
    finally:
        page.close()


def test_chase_camera_follows_a_rollout(browser, server):
    page, s = open_page(browser, server, 1)
    try:
        page.get_by_role("tab", name="Rollout").click()
        start = np.asarray(s.client.camera.position, float).copy()
        for _ in range(3):
            s.tabs.rollout.request("step")
            wait_until(lambda: not s.worker.busy, 60, "a rollout step")
        pose = s.tabs.rollout.rollout.pose
        _, want = s.camera_target(pose)
        wait_until(lambda: np.allclose(s.client.camera.position, want, atol=0.05), 30, "the page's camera behind the rollout's robot")
        assert np.linalg.norm(want - start) > 0.05
    finally:
        page.close()


def test_checkpoint_picker_and_compare_mode_in_the_page(browser, server, tmp_path_factory):
    page, s = open_page(browser, server, 1)
    try:
        page.get_by_role("tab", name="Models").click()
        page.get_by_text("Compare with").first.wait_for(timeout=30_000)
        page.get_by_role("button", name="Compare", exact=True).click()
        wait_until(lambda: s.tabs.models.compare_view is not None and not s.worker.busy, 90, "the comparison")
        assert any(n.startswith("/compare/cand_") for n in s.client.scene._handle_from_node_name)
        page.get_by_text("choose the same path").or_(page.get_by_text("choose different paths")).first.wait_for(timeout=30_000)
    finally:
        page.close()


def test_exported_page_opens_without_the_server(browser, server, tmp_path):
    from app.state import ROBOT_RGB

    page, s = open_page(browser, server, 1)
    try:
        for _ in range(2):
            s.tabs.rollout.request("step")
            wait_until(lambda: not s.worker.busy, 60, "a rollout step")
        html = s.tabs.rollout.export_page()
    finally:
        page.close()
    out = tmp_path / "recording.html"
    out.write_bytes(html)
    ctx = browser.new_context(viewport=VIEWPORT, offline=True)  # no network: nothing can come from a server
    p = ctx.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    try:
        p.goto(out.as_uri())
        p.locator("canvas").first.wait_for(timeout=60_000)

        def drawn() -> bool:
            img = canvas_pixels(p).reshape(-1, 3).astype(int)
            return img.std() > 15 and colour_present(img.reshape(1, -1, 3), (255, 140, 0), share=0.0002)

        wait_until(drawn, 90, "the recorded rollout (orange path) drawn by the standalone page")
        assert not errors, errors
    finally:
        ctx.close()
