"""The NavWM Explorer at the Python level (issue 6): a real viser server on a free port, a headless
websocket client per "tab", GUI handles driven from Python, and the resulting scene nodes, images and
numbers asserted. Tiny untrained checkpoint + one-scene benchmark, so this runs in seconds on CPU."""

from __future__ import annotations

import contextlib
import json
import shutil
import threading
import time

import numpy as np
import pytest
import torch

from app import views
from app.main import AppConfig, ExplorerApp, check_data_roots, ensure_benchmark, main, parse_args
from app.resources import UPSTREAM_SPACINGS, resolve_data_folder
from app.testing import HeadlessClient, free_port, make_tiny_benchmark, make_tiny_checkpoint, make_upstream_folder
from app.worker import LatestWorker
from navwm.data.gnm import GNMRoot, read_frame, write_splits, write_trajectory
from navwm.render.camera import camera_axes

WAIT = 60.0


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("app")
    return {"bench": make_tiny_benchmark(d / "bench"), "ckpt": make_tiny_checkpoint(d / "ckpt"), "dir": d}


@pytest.fixture(scope="module")
def server(assets):
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=assets["ckpt"], data=assets["bench"], precision="float32"))
    yield app
    app.stop()


@pytest.fixture(scope="module")
def tab(server):
    client = HeadlessClient(server.url)
    (session,) = server.wait_for_sessions(1)
    assert session.wait_idle(WAIT)
    yield session
    client.close()


def nodes(session) -> set[str]:
    return set(session.client.scene._handle_from_node_name)


def press(button) -> None:
    button.value = False  # viser runs a button's callbacks whenever its value is assigned


def wait_until_true(cond, timeout: float = 10.0) -> None:
    t0 = time.time()
    while not cond():
        assert time.time() - t0 < timeout, "condition not reached in time"
        time.sleep(0.02)


def settle(session) -> None:
    assert session.wait_idle(WAIT), "worker did not finish"


# ---------------------------------------------------------------------------------------------- pure views


def test_camera_quaternion_matches_renderer_axes():
    for yaw in (-2.5, -0.3, 0.0, 1.0, 3.1):
        w, x, y, z = views.camera_wxyz(yaw)
        r = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        torch.testing.assert_close(torch.tensor(r), torch.tensor(camera_axes(np.array([yaw]))[0]), atol=1e-9, rtol=0)


def test_colour_maps_and_video():
    d = np.array([[0.0, 1.0], [4.0, np.inf]])
    rgb = views.colorize_depth(d, max_depth=4.0)
    assert rgb.shape == (2, 2, 3) and (rgb[0, 0] == 0).all() and (rgb[1, 1] == 0).all()
    assert not (rgb[0, 1] == rgb[1, 0]).all()  # near and far differ
    sem = views.colorize_semantic(np.array([[0, 1], [255, 2]], np.uint8))
    assert tuple(sem[0, 0]) == (135, 206, 235) and tuple(sem[1, 0]) == (0, 0, 0)
    g = views.grid([[np.zeros((8, 8, 3), np.uint8)] * 3, [np.zeros((4, 4, 3), np.uint8)]], ["a", "b"], size=16)
    assert g.shape == (2 * 19 + 3, 3 * 19 + 3, 3)
    frames = [np.full((16, 16, 3), 40 * i, np.uint8) for i in range(4)]
    assert views.encode_video(frames, "gif")[:4] == b"GIF8"
    assert len(views.encode_video(frames, "mp4")) > 100
    with pytest.raises(ValueError, match="no frames"):
        views.encode_video([], "gif")


def test_feature_maps_to_colours():
    f = np.zeros((2, 5, 4, 4))
    f[:, :, :, 2:] = np.arange(5.0)[None, :, None, None]  # right half: one feature vector, left half: zero
    rgb = views.colorize_features(f)
    assert rgb.shape == (2, 4, 4, 3) and rgb.dtype == np.uint8
    left, right = rgb[:, :, :2].reshape(-1, 3), rgb[:, :, 2:].reshape(-1, 3)
    assert (left == left[0]).all() and (right == right[0]).all() and not (left[0] == right[0]).all()
    with pytest.raises(ValueError, match="feature maps"):
        views.colorize_features(np.zeros((4, 4, 3)))


@pytest.mark.parametrize("scores,probs,chosen", [(np.array([1.0, -np.inf, 0.5]), np.array([0.2, 0.5, 0.3]), 0),
                                                 (None, np.zeros(1), None), (np.array([np.nan, 2.0]), np.array([0.4, 0.6]), None)])
def test_score_chart_fast_path_equals_plotlys_validated_figure(scores, probs, chosen):
    """The unvalidated score chart (issue 15: ~1 ms instead of ~15) sends the JSON plotly's checked one does."""
    fast, checked = views.score_figure(scores, probs, chosen, "latent"), views.score_figure_checked(scores, probs, chosen, "latent")
    assert json.loads(fast.to_json()) == json.loads(checked.to_json())
    assert len(fast.data) == len(checked.data) and list(fast.data[-1].y) == list(checked.data[-1].y)


def test_worker_newer_request_supersedes_older():
    w = LatestWorker("t")
    gate, ran = threading.Event(), []
    w.submit("a", lambda t: gate.wait(5))  # occupies the thread
    time.sleep(0.05)
    tickets = [w.submit("plan", lambda t, i=i: ran.append(i)) for i in range(5)]
    assert not w.is_current(tickets[0]) and w.is_current(tickets[-1])
    gate.set()
    assert w.wait_idle(5)
    assert ran == [4] and w.dropped == 4  # only the newest of the queued requests ran
    errors = []
    w2 = LatestWorker("e", on_error=lambda lane, e, tb: errors.append((lane, str(e))))
    w2.submit("x", lambda t: 1 / 0)
    w2.submit("y", lambda t: ran.append("after"))
    assert w2.wait_idle(5) and errors == [("x", "division by zero")] and ran[-1] == "after"  # a failing job never kills the worker
    w.close()
    w2.close()


def test_worker_runs_every_job_inside_its_around_context():
    """LatestWorker(around=...): one context on the worker's thread, entered before its first job and
    left when it closes (the model worker's navwm.inference.kept_casts)."""
    log = []

    @contextlib.contextmanager
    def around():
        log.append(("enter", threading.current_thread().name))
        yield
        log.append("exit")

    w = LatestWorker("a", around=around)
    for lane in ("x", "y"):
        w.submit(lane, lambda t: log.append(t.lane))
        assert w.wait_idle(5)
    w.close()
    w._thread.join(5)
    assert log == [("enter", "navwm-worker-a"), "x", "y", "exit"]


def test_cli_defaults_and_validation():
    cfg = parse_args([])
    assert (cfg.host, cfg.port, str(cfg.checkpoint), str(cfg.data)) == ("127.0.0.1", 8080, "checkpoints/navwm", "data/benchmark")
    with pytest.raises(ValueError, match="port"):
        AppConfig(port=70000)


# ---------------------------------------------------------------------------------------------- one tab


def test_connect_shows_scene_observation_and_plan(tab):
    s = tab
    assert s.obs is not None and s.obs.world is not None  # a benchmark trajectory with its scene
    n = nodes(s)
    assert {"/world/mesh", "/obs/robot", "/obs/future", "/plan/anchors", "/goal/marker"} <= n
    k = len(s.plan.candidates)
    assert {f"/plan/cand_{i}" for i in range(k)} <= n  # the K candidate curves
    assert s.tabs.plan.plan_count >= 1 and s.plan.chosen is not None  # auto-plan on connect, with a planner choice
    m = s.res.predictor().cfg.frames.context
    assert s.tabs.observe.obs_img.image.shape[1] == (m + 1) * (views.TILE_PX + views.PAD_PX) + views.PAD_PX  # context + current


def test_first_view_aims_the_camera_and_becomes_the_initial_camera(server, tab):
    """The chase camera looks at the robot from behind, and new pages / "Reset view" start from that view."""
    look_at, position = tab.camera_target(tab.obs.pose)
    wait_until_true(lambda: np.allclose(tab.client.camera.position, position, atol=0.01))
    assert np.allclose(tab.client.camera.look_at, look_at, atol=0.01)
    assert np.allclose(server.server.initial_camera.position, position) and np.allclose(server.server.initial_camera.look_at, look_at)
    assert np.hypot(*(look_at[:2] - tab.obs.pose[:2])) == pytest.approx(2.0)  # just ahead of the robot


def test_plan_button_uses_the_planner_and_sends_every_candidate(tab):
    from navwm.eval.planner import CEMConfig, PlannerConfig, make_plan

    s = tab
    before = s.tabs.plan.plan_count
    s.tabs.plan.seed_num.value = 3  # auto re-plan
    press(s.tabs.plan.plan_btn)
    settle(s)
    assert s.tabs.plan.plan_count > before
    v = s.plan
    k, n = v.candidates.shape[:2]
    # All K x N imagined frames went to the page in the foresight image (64 px tiles).
    assert s.tabs.plan.foresight_img.image.shape[:2] == (k * 67 + 3, n * 67 + 3)
    assert all(f"/plan/imagined/c{i}_{j}" in nodes(s) for i in range(k) for j in range(n))
    # The app's scores are exactly what the evaluation planner computes for the same inputs.
    p = s.res.predictor()
    ref = make_plan(p, v.obs.context, v.obs.obs, v.goal.image, "foresight", v.obs.spacing,
                    PlannerConfig(scorer=s.tabs.plan.scorer_dd.value, top_k=int(s.tabs.plan.k_slider.value), steps=int(s.tabs.plan.steps_slider.value), seed=3),
                    CEMConfig(), rng=np.random.default_rng(3))  # fmt: skip
    torch.testing.assert_close(torch.tensor(v.scores), torch.tensor(ref.scores), atol=1e-6, rtol=0)
    assert v.chosen == ref.index and f"c{ref.index}" in s.tabs.plan.why_md.content
    assert s.tabs.plan.last_plan_ms["sent"] > 0 and "chosen candidate's frames sent" in s.tabs.plan.latency_md.content and s.tabs.plan.last_plan_ms["chosen_sent"] <= s.tabs.plan.last_plan_ms["sent"]
    assert len(s.tabs.plan.chart.figure.data[0].y) == k  # one score bar per candidate
    # Candidate panel: imagined, the depth warp it started from (issue 13), recorded, scene-at-pose,
    # depth and semantics rows, real and predicted.
    s.tabs.plan.cand_slider.value = (v.chosen + 1) % k
    settle(s)
    assert v.prior_frames is not None and v.prior_visible.shape == v.prior_frames.shape[:-1]
    assert s.tabs.plan.cand_img.image.shape[0] == 8 * (views.TILE_PX + views.PAD_PX) + views.PAD_PX
    assert "ATE vs recorded path" in s.tabs.plan.cand_md.content


def test_top_k_and_policies(tab):
    s = tab
    s.tabs.plan.k_slider.value = 2
    settle(s)
    assert np.isinf(s.plan.scores).sum() == len(s.plan.scores) - 2  # only the 2 most probable competed
    assert sum(name.startswith("/plan/cand_") for name in nodes(s)) == 2 + (s.plan.chosen not in np.argsort(-s.plan.probs)[:2])
    s.tabs.plan.policy_dd.value = "cem"
    settle(s)
    assert s.plan.planner == "cem" and s.plan.frames.shape[1] == 1 and "cem" in s.tabs.plan.why_md.content
    s.tabs.plan.policy_dd.value = "foresight"
    s.tabs.plan.k_slider.value = 4
    settle(s)


def test_goal_modes_and_bad_input(tab):
    s = tab
    tr = s.obs.traj
    s.tabs.observe.goal_offset.value = 60  # past the end of a short trajectory
    settle(s)
    assert "beyond the end" in s.messages[-1] and s.goal.index == len(tr) - 1
    s.tabs.observe.goal_dd.value = "no goal"
    settle(s)
    assert s.plan.chosen is None and "goal-free" in s.tabs.plan.why_md.content and "/goal/marker" not in nodes(s)
    # Floor click: a ray straight down onto the next recorded position places the goal there.
    s.tabs.observe.goal_dd.value = "floor click"
    x, y = tr.position[min(s.obs.t + 5, len(tr) - 1)]
    s._guard(lambda: s.tabs.observe.on_scene_click(np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0])))
    settle(s)
    assert s.goal.label == "floor goal" and s.goal.image.shape == (32, 32, 3)
    torch.testing.assert_close(torch.tensor(s.goal.pose[:2]), torch.tensor([x, y]), atol=1e-4, rtol=0)
    assert "/goal/view" in nodes(s) and s.plan.chosen is not None
    # Open sky and walls give a clear message and leave the goal where it was.
    s._guard(lambda: s.tabs.observe.on_scene_click(np.array([-500.0, -500.0, 5.0]), np.array([0.0, 0.0, 1.0])))
    assert "open sky" in s.messages[-1]
    s._guard(lambda: s.tabs.observe.on_scene_click(np.array([x, y, 1.0]), np.array([0.0, 0.0, 1.0])))  # up: the ceiling
    assert "not the floor" in s.messages[-1]
    torch.testing.assert_close(torch.tensor(s.goal.pose[:2]), torch.tensor([x, y]), atol=1e-4, rtol=0)
    s.tabs.observe.goal_dd.value = "later frame"
    s.tabs.observe.goal_offset.value = 8
    settle(s)


def test_teleop_commands_and_reset(tab):
    s = tab
    for name in ("forward", "forward", "left"):
        for cb in s.commands[name]._impl.trigger_cb:  # what a hotkey press runs
            cb(None)
        settle(s)
    assert s.tabs.teleop.teleop_steps == 3 and len(s.tabs.teleop.teleop.path) == 4
    assert {"/teleop/path", "/teleop/robot"} <= nodes(s)
    assert s.tabs.teleop.tele_img.image.shape[1] == 2 * (views.TILE_PX + views.PAD_PX) + views.PAD_PX  # imagined | real
    assert s.tabs.teleop.teleop.pose[0] > 1.5  # moved forward about two spacing units
    for cb in s.commands["reset"]._impl.trigger_cb:
        cb(None)
    settle(s)  # callbacks only queue their handler on the tab's ui thread
    assert s.tabs.teleop.teleop is None and "/teleop/path" not in nodes(s)


def test_rollouts_in_three_modes_and_export(tab):
    s = tab
    s.tabs.rollout.ro_mode.value = "dataset replay"
    for _ in range(3):
        press(s.tabs.rollout.ro_step_btn)
        settle(s)
    rec = s.tabs.rollout.rollout_log[-1]
    assert rec["step"] == 3 and rec["ate"] == pytest.approx(0.0, abs=1e-9)  # replay is the recorded path
    assert "ATE 0.000" in s.tabs.rollout.ro_md.content and {"/rollout/path", "/rollout/robot"} <= nodes(s)
    for mode in ("imagined (paper)", "closed loop (simulator)"):
        s.tabs.rollout.ro_mode.value = mode  # resets the rollout
        settle(s)
        assert s.tabs.rollout.rollout is None
        press(s.tabs.rollout.ro_step_btn)
        settle(s)
        assert s.tabs.rollout.rollout.config.mode == {"imagined (paper)": "imagined", "closed loop (simulator)": "closed_loop"}[mode]
        assert s.tabs.rollout.rollout_log[-1]["chosen"] is not None and np.isfinite(s.tabs.rollout.rollout_log[-1]["distance_to_goal_m"])
    press(s.tabs.rollout.ro_play_btn)
    settle(s)
    assert s.tabs.rollout.rollout.done and not s.tabs.rollout.playing  # played to success or budget
    video, js = s.tabs.rollout.export("gif")
    assert video[:4] == b"GIF8"
    rec = json.loads(js)
    assert rec["kind"] == "rollout" and rec["mode"] == "closed_loop" and len(rec["steps"]) == len(s.tabs.rollout.rollout_log)
    assert {"candidates", "scores", "chosen", "pose"} <= set(rec["steps"][0]) and "plan" in rec


def test_two_tabs_keep_separate_state(server, tab):
    other = HeadlessClient(server.url)
    try:
        sessions = server.wait_for_sessions(2)
        s2 = next(s for s in sessions if s is not tab)
        settle(s2)
        t1 = tab.obs.t
        plans1 = tab.tabs.plan.plan_count
        s2.tabs.observe.t_slider.value = min(t1 + 3, s2.tabs.observe.t_slider.max)
        settle(s2)
        assert s2.obs.t != t1 and tab.obs.t == t1 and tab.tabs.plan.plan_count == plans1
        assert s2.client.scene is not tab.client.scene and "/world/mesh" in nodes(s2)
    finally:
        other.close()


# ---------------------------------------------------------------------------------------------- bad input


def test_missing_and_mismatched_checkpoint_keep_the_app_running(assets, tmp_path):
    bad = tmp_path / "bad_ckpt"
    shutil.copytree(assets["ckpt"], bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["backbone"]["n_layers"] = 2  # the weights no longer match the config
    (bad / "config.json").write_text(json.dumps(cfg))
    for ckpt, expect in ((tmp_path / "nope", "does not exist"), (bad, "does not match")):
        app = ExplorerApp(AppConfig(port=free_port(), checkpoint=ckpt, data=assets["bench"], precision="float32"))
        client = HeadlessClient(app.url)
        try:
            (s,) = app.wait_for_sessions(1)
            settle(s)
            assert expect in s.status.content and "model unavailable" in s.status.content
            assert s.obs is not None and "/world/mesh" in nodes(s)  # the data views still work
            press(s.tabs.plan.plan_btn)
            settle(s)
            assert "cannot plan" in s.messages[-1]
            s.tabs.teleop.request("forward")
            assert "cannot drive" in s.messages[-1]
        finally:
            client.close()
            app.stop()


# ---------------------------------------------------------------------------------------------- real robot data
# Upstream GNM processing (RECON, SCAND, ...) leaves frames + traj_data.pkl only: no meta.json (so no
# scene), no depth / semantic labels, often no data_config.yaml or split files in the root.


def failures(session) -> list[str]:
    """Messages of jobs that raised (the worker turns an exception into "<lane> failed: ...")."""
    return [m for m in session.messages if " failed: " in m]


@contextlib.contextmanager
def open_app(ckpt, data, extra=()):
    """A fresh server on a free port with one connected headless tab -> (app, session)."""
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=ckpt, data=data, extra_data=tuple(extra), precision="float32"))
    client = HeadlessClient(app.url)
    try:
        (s,) = app.wait_for_sessions(1)
        settle(s)
        yield app, s
    finally:
        client.close()
        app.stop()


@pytest.fixture(scope="module")
def real(assets):
    """An upstream-style root written by the GNM writer, and a mixed root (one benchmark dataset with
    one real-robot trajectory added beside its scene trajectories)."""
    d = assets["dir"]
    up = make_upstream_folder(d / "upstream", assets["bench"], "scand", offset=(120.0, -40.0))
    mixed = d / "mixed"
    shutil.copytree(assets["bench"], mixed)
    gnm = GNMRoot(mixed)
    ds = gnm.datasets[0]
    src = gnm.load_trajectory(ds, gnm.traj_names(ds, "test")[0])
    write_trajectory(mixed, ds, "robot_0", np.stack([read_frame(f) for f in src.frames]), src.position, src.yaw)
    write_splits(mixed, ds, gnm.traj_names(ds, "train"), gnm.traj_names(ds, "test") + ["robot_0"])
    return {"up": up, "mixed": mixed, "mixed_ds": ds}


def test_cli_accepts_real_robot_roots_and_never_writes_into_them(real, assets, tmp_path):
    up = real["up"]
    before = sorted(p.relative_to(up) for p in up.rglob("*"))
    cfg = parse_args(["--data", str(up), "--extra-data", str(up / "scand"), "--extra-data", str(assets["bench"])])
    ensure_benchmark(cfg)  # real robot data without data_config.yaml: used as it is, no benchmark generated into it
    check_data_roots(cfg)
    assert sorted(p.relative_to(up) for p in up.rglob("*")) == before
    root, datasets = resolve_data_folder(up / "scand")  # a dataset folder opens as that dataset of its parent
    assert root.root == up and datasets == ["scand"]
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("not GNM data")
    with pytest.raises(FileNotFoundError, match="not a GNM folder"):
        ensure_benchmark(parse_args(["--data", str(junk)]))
    with pytest.raises(ValueError, match=r"--extra-data .*nope"):
        check_data_roots(parse_args(["--data", str(up), "--extra-data", str(tmp_path / "nope")]))
    assert main(["--data", str(up), "--extra-data", str(junk), "--no-generate"]) == 2  # refused before serving


def test_real_robot_folder_from_extra_data(assets, real):
    up = real["up"]
    with open_app(assets["ckpt"], assets["bench"], extra=(up,)) as (app, s):
        assert str(up) in s.tabs.observe.root_dd.options  # --extra-data
        s.tabs.observe.root_dd.value = str(up)
        settle(s)
        tr = s.obs.traj
        assert s.obs.world is None and tr.meta is None and tr.depth is None and tr.semantic is None
        assert s.obs.spacing == UPSTREAM_SPACINGS["scand"]  # no data_config.yaml: the published spacing
        # Ground plane + grid instead of the scene mesh, under the whole recorded path.
        n = nodes(s)
        assert {"/world/ground", "/world/grid", "/obs/robot"} <= n and "/world/mesh" not in n
        ground = np.asarray(s.client.scene._handle_from_node_name["/world/ground"].vertices)
        assert np.allclose(ground[:, 2], 0.0)
        assert (ground[:, :2].min(0) < tr.position.min(0)).all() and (ground[:, :2].max(0) > tr.position.max(0)).all()
        # A frame selection: the robot and the path follow the slider.
        t = len(tr) // 2
        s.tabs.observe.t_slider.value = t
        settle(s)
        assert s.obs.t == t and np.allclose(s.obs.pose, [*tr.position[t], tr.yaw[t]])
        assert {"/obs/past", "/obs/future"} <= nodes(s)
        # The notice says what is off and why; those controls are not offered.
        md = s.data_notice.content
        assert s.data_notice.visible and "no 3D scene" in md
        assert "closed-loop rollout" in md and "floor-click goals" in md and "ground-truth depth and semantics" in md
        assert "closed loop (simulator)" not in s.tabs.rollout.ro_mode.options and "floor click" not in s.tabs.observe.goal_dd.options
        # The plan: K candidates with their imagined frames and predicted depth / semantics.
        v = s.plan
        k, nh = v.candidates.shape[:2]
        assert v.obs.traj.name == tr.name and v.obs.t == t and v.chosen is not None
        assert v.frames.shape == (k, nh, 32, 32, 3) and v.depth is not None and v.sim_frames is None
        assert all(f"/plan/imagined/c{i}_{j}" in nodes(s) for i in range(k) for j in range(nh))
        # Candidate panel: imagined, depth warp, recorded, predicted depth, predicted semantics (no real labels, no scene).
        assert s.tabs.plan.cand_img.image.shape[0] == 5 * (views.TILE_PX + views.PAD_PX) + views.PAD_PX
        assert "no depth and no semantics" in s.tabs.plan.cand_md.content
        # A stale closed-loop request (e.g. a page that still shows the old option) is refused, not crashed.
        s.tabs.rollout.ro_mode.value = "closed loop (simulator)"
        press(s.tabs.rollout.ro_step_btn)
        settle(s)
        assert s.tabs.rollout.rollout is None and "no closed loop (simulator) rollout here" in s.messages[-1]
        # A stale "floor click" goal mode is refused by its handler on the tab's ui thread, which puts the
        # control back; waited for, since a click checked while that handler may still run races it.
        s.tabs.observe.goal_dd.value = "floor click"
        settle(s)
        assert "'floor click' is not one of the offered values" in s.messages[-1] and s.tabs.observe.goal_dd.value == "later frame"
        # A click while the control still holds it says why floor clicks are off (set without its handler).
        s._set(s.tabs.observe.goal_dd, value="floor click")
        s._guard(lambda: s.tabs.observe.on_scene_click(np.array([*tr.position[t], 1.0]), np.array([0.0, 0.0, -1.0])))
        assert "benchmark scene" in s.messages[-1]
        s.tabs.observe.goal_dd.value = "later frame"
        settle(s)
        # Imagined-only rollout, replay and teleop still work.
        s.tabs.rollout.ro_mode.value = "imagined (paper)"
        press(s.tabs.rollout.ro_step_btn)
        settle(s)
        assert s.tabs.rollout.rollout.config.mode == "imagined" and s.tabs.rollout.rollout_log[-1]["chosen"] is not None
        s.tabs.rollout.ro_mode.value = "dataset replay"
        for _ in range(2):
            press(s.tabs.rollout.ro_step_btn)
            settle(s)
        assert s.tabs.rollout.rollout_log[-1]["step"] == 2 and s.tabs.rollout.rollout_log[-1]["ate"] == pytest.approx(0.0, abs=1e-9)
        s.tabs.teleop.request("forward")
        settle(s)
        assert s.tabs.teleop.teleop_steps == 1 and "/teleop/robot" in nodes(s)
        assert not failures(s)


def test_mixed_root_switches_per_trajectory(assets, real):
    with open_app(assets["ckpt"], real["mixed"]) as (app, s):
        assert s.tabs.observe.dataset_dd.value == real["mixed_ds"] and "robot_0" in s.tabs.observe.traj_dd.options
        scene_traj = next(n for n in s.tabs.observe.traj_dd.options if n != "robot_0")
        for name, has_scene in ((scene_traj, True), ("robot_0", False), (scene_traj, True)):
            s.tabs.observe.traj_dd.value = name
            settle(s)
            n = nodes(s)
            assert (s.obs.world is not None) == has_scene
            assert ("/world/mesh" in n) == has_scene and ("/world/ground" in n) == (not has_scene)
            assert ("closed loop (simulator)" in s.tabs.rollout.ro_mode.options) == has_scene
            assert ("floor click" in s.tabs.observe.goal_dd.options) == has_scene
            assert s.data_notice.visible == (not has_scene)
            assert (s.plan.sim_frames is not None) == has_scene and s.plan.frames is not None
        assert not failures(s)


# ---------------------------------------------------------------------------------------------- baseline checkpoints
# navwm-train --baseline vint|nomad / --head gmm / --no-world-model / --no-trajectory: same checkpoint
# format, fewer parts. The app loads them, switches off what they lack and says why.


def test_feature_semantics_checkpoint_on_labelled_real_data(assets, tmp_path):
    """A checkpoint trained on pseudo-labelled robot data predicts SAM-like feature maps; a folder that
    navwm-label has labelled (depth/{i}.png, semantic_features/{i}.npy) shows its real rows too."""
    ckpt = make_tiny_checkpoint(assets["dir"] / "ckpt_features", semantic_features=6)
    src = GNMRoot(assets["bench"])
    ds = src.datasets[0]
    tr0 = src.load_trajectory(ds, src.traj_names(ds, "test")[0])
    rgb = np.stack([read_frame(f) for f in tr0.frames])
    depth = np.stack([src.read_depth(f) for f in tr0.depth])
    root = tmp_path / "labelled"
    d = write_trajectory(root, "sacson", "run_0", rgb, tr0.position, tr0.yaw, depth=depth)  # no meta, no class labels
    (d / "semantic_features").mkdir()
    rng = np.random.default_rng(0)
    for i in range(len(rgb)):  # what navwm-label writes: float16 (C, r, r) at the reasoning head's resolution
        np.save(d / "semantic_features" / f"{i}.npy", rng.standard_normal((6, 8, 8)).astype(np.float16))
    with open_app(ckpt, root) as (app, s):
        v = s.plan
        assert s.obs.world is None and s.obs.spacing == UPSTREAM_SPACINGS["sacson"]
        assert v.semantic.shape == (*v.candidates.shape[:2], 6, 8, 8)  # (K, N, S, r, r)
        # imagined, depth warp, recorded, predicted depth, real depth, predicted features, real features
        assert s.tabs.plan.cand_img.image.shape[0] == 7 * (views.TILE_PX + views.PAD_PX) + views.PAD_PX
        assert "principal components" in s.tabs.plan.legend.content
        assert s.data_notice.visible and "ground-truth" not in s.data_notice.content  # labelled: only the scene is missing
        assert not s.model_notice.visible and not failures(s)


@pytest.mark.parametrize("kind", ["vint", "gmm", "no_trajectory"])
def test_baseline_checkpoint_loads_with_missing_features_off(assets, real, kind):
    spec = {"vint": dict(head="regression", world_model=False, reasoning=False), "gmm": dict(head="gmm"),
            "no_trajectory": dict(trajectory=False)}[kind]  # fmt: skip
    ckpt = make_tiny_checkpoint(assets["dir"] / f"ckpt_{kind}", **spec)
    with open_app(ckpt, assets["bench"], extra=(real["up"],)) as (app, s):
        caps = s.res.capabilities()
        assert not caps.anchors and s.model_notice.visible and "baseline" in s.model_notice.content
        assert s.tabs.plan.plan_count >= 1 and not failures(s)  # the plan on connect was computed and drawn
        assert "/plan/anchors" not in nodes(s)  # no codebook to draw
        v = s.plan
        if kind == "vint":  # no world model: the planner falls back to the head's own proposals
            assert "no world model" in s.model_notice.content and "no anchor codebook" in s.model_notice.content
            assert "cem" not in s.tabs.plan.policy_dd.options and s.tabs.plan.scorer_dd.options == ("intent",) and s.tabs.plan.scorer_dd.disabled
            assert s.tabs.plan.steps_slider.disabled and all(b.disabled for b in s.tabs.teleop.tele_btns.values())
            p = s.res.predictor()
            pred = p.predict(v.obs.context, v.obs.obs, v.goal.image, spacing=v.obs.spacing, imagine=False)
            assert v.planner == "foresight" and v.scorer == "intent" and v.chosen == 0 and v.frames is None
            np.testing.assert_allclose(v.candidates, pred.waypoints, atol=1e-6)  # (1, N, 3): the regressed path
            assert v.candidates.shape[0] == 1 and "/plan/cand_0" in nodes(s) and "nothing imagined" in s.tabs.plan.latency_md.content
            s.tabs.teleop.request("forward")
            assert s.tabs.teleop.teleop is None and "no world model" in s.messages[-1]
            assert s.tabs.rollout.ro_mode.options == ("closed loop (simulator)", "dataset replay")  # no imagined rollout
            press(s.tabs.rollout.ro_step_btn)  # closed loop on the benchmark scene, deciding by the proposals
            settle(s)
            assert s.tabs.rollout.rollout.config.mode == "closed_loop" and s.tabs.rollout.rollout_log[-1]["chosen"] == 0
            s.tabs.observe.root_dd.value = str(real["up"])  # real robot data + no world model: only replay is left
            settle(s)
            assert s.tabs.rollout.ro_mode.options == ("dataset replay",) and s.plan.obs.world is None and s.plan.frames is None
        elif kind == "gmm":  # a full NavWM with the mixture head: everything but the anchors
            assert "no world model" not in s.model_notice.content and "gmm head" in s.model_notice.content
            assert v.frames is not None and v.frames.shape[:2] == v.candidates.shape[:2] and v.depth is not None
            s.tabs.teleop.request("forward")
            settle(s)
            assert s.tabs.teleop.teleop_steps == 1
        else:  # no trajectory head: only the CEM planner, which samples its own action sequences
            assert s.tabs.plan.policy_dd.options == ("cem",) and "no trajectory head" in s.model_notice.content
            assert v.planner == "cem" and v.chosen is not None and v.frames.shape[1] == 1
            s.tabs.observe.goal_dd.value = "no goal"
            settle(s)
            assert s.plan is v and "no trajectory head" in s.messages[-1]  # nothing to plan without a goal, said so
        assert not failures(s)
