"""The NavWM Explorer at the Python level (issue 6): a real viser server on a free port, a headless
websocket client per "tab", GUI handles driven from Python, and the resulting scene nodes, images and
numbers asserted. Tiny untrained checkpoint + one-scene benchmark, so this runs in seconds on CPU."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from app import views
from app.main import AppConfig, ExplorerApp, parse_args
from app.testing import HeadlessClient, free_port, make_tiny_benchmark, make_tiny_checkpoint
from app.worker import LatestWorker
from navwm.render.camera import camera_axes

WAIT = 60.0


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("app")
    return {"bench": make_tiny_benchmark(d / "bench"), "ckpt": make_tiny_checkpoint(d / "ckpt"), "dir": d}


@pytest.fixture(scope="module")
def server(assets):
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=assets["ckpt"], data=assets["bench"]))
    yield app
    app.stop()


@pytest.fixture(scope="module")
def tab(server):
    client = HeadlessClient(server.url)
    (session,) = server.wait_for_sessions(1)
    assert session.worker.wait_idle(WAIT)
    yield session
    client.close()


def nodes(session) -> set[str]:
    return set(session.client.scene._handle_from_node_name)


def press(button) -> None:
    button.value = False  # viser runs a button's callbacks whenever its value is assigned


def settle(session) -> None:
    assert session.worker.wait_idle(WAIT), "worker did not finish"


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
    assert s.plan_count >= 1 and s.plan.chosen is not None  # auto-plan on connect, with a planner choice
    m = s.res.predictor().cfg.frames.context
    assert s.obs_img.image.shape[1] == (m + 1) * (views.TILE_PX + views.PAD_PX) + views.PAD_PX  # context + current


def test_plan_button_uses_the_planner_and_sends_every_candidate(tab):
    from navwm.eval.planner import CEMConfig, PlannerConfig, make_plan

    s = tab
    before = s.plan_count
    s.seed_num.value = 3  # auto re-plan
    press(s.plan_btn)
    settle(s)
    assert s.plan_count > before
    v = s.plan
    k, n = v.candidates.shape[:2]
    # All K x N imagined frames went to the page in the foresight image (64 px tiles).
    assert s.foresight_img.image.shape[:2] == (k * 67 + 3, n * 67 + 3)
    assert all(f"/plan/imagined/c{i}_{j}" in nodes(s) for i in range(k) for j in range(n))
    # The app's scores are exactly what the evaluation planner computes for the same inputs.
    p = s.res.predictor()
    ref = make_plan(p, v.obs.context, v.obs.obs, v.goal.image, "foresight", v.obs.spacing,
                    PlannerConfig(scorer=s.scorer_dd.value, top_k=int(s.k_slider.value), steps=int(s.steps_slider.value), seed=3),
                    CEMConfig(), rng=np.random.default_rng(3))  # fmt: skip
    torch.testing.assert_close(torch.tensor(v.scores), torch.tensor(ref.scores), atol=1e-6, rtol=0)
    assert v.chosen == ref.index and f"c{ref.index}" in s.why_md.content
    assert s.last_plan_ms["sent"] > 0 and "ms / imagined frame" in s.latency_md.content
    assert len(s.chart.figure.data[0].y) == k  # one score bar per candidate
    # Candidate panel: imagined, recorded, scene-at-pose, depth and semantics rows, real and predicted.
    s.cand_slider.value = (v.chosen + 1) % k
    assert s.cand_img.image.shape[0] == 7 * (views.TILE_PX + views.PAD_PX) + views.PAD_PX
    assert "ATE vs recorded path" in s.cand_md.content


def test_top_k_and_policies(tab):
    s = tab
    s.k_slider.value = 2
    settle(s)
    assert np.isinf(s.plan.scores).sum() == len(s.plan.scores) - 2  # only the 2 most probable competed
    assert sum(name.startswith("/plan/cand_") for name in nodes(s)) == 2 + (s.plan.chosen not in np.argsort(-s.plan.probs)[:2])
    s.policy_dd.value = "cem"
    settle(s)
    assert s.plan.planner == "cem" and s.plan.frames.shape[1] == 1 and "cem" in s.why_md.content
    s.policy_dd.value = "foresight"
    s.k_slider.value = 4
    settle(s)


def test_goal_modes_and_bad_input(tab):
    s = tab
    tr = s.obs.traj
    s.goal_offset.value = 60  # past the end of a short trajectory
    settle(s)
    assert "beyond the end" in s.messages[-1] and s.goal.index == len(tr) - 1
    s.goal_dd.value = "no goal"
    settle(s)
    assert s.plan.chosen is None and "goal-free" in s.why_md.content and "/goal/marker" not in nodes(s)
    # Floor click: a ray straight down onto the next recorded position places the goal there.
    s.goal_dd.value = "floor click"
    x, y = tr.position[min(s.obs.t + 5, len(tr) - 1)]
    s._guard(lambda: s.on_scene_click(np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0])))
    settle(s)
    assert s.goal.label == "floor goal" and s.goal.image.shape == (32, 32, 3)
    torch.testing.assert_close(torch.tensor(s.goal.pose[:2]), torch.tensor([x, y]), atol=1e-4, rtol=0)
    assert "/goal/view" in nodes(s) and s.plan.chosen is not None
    # Open sky and walls give a clear message and leave the goal where it was.
    s._guard(lambda: s.on_scene_click(np.array([-500.0, -500.0, 5.0]), np.array([0.0, 0.0, 1.0])))
    assert "open sky" in s.messages[-1]
    s._guard(lambda: s.on_scene_click(np.array([x, y, 1.0]), np.array([0.0, 0.0, 1.0])))  # up: the ceiling
    assert "not the floor" in s.messages[-1]
    torch.testing.assert_close(torch.tensor(s.goal.pose[:2]), torch.tensor([x, y]), atol=1e-4, rtol=0)
    s.goal_dd.value = "later frame"
    s.goal_offset.value = 8
    settle(s)


def test_teleop_commands_and_reset(tab):
    s = tab
    for name in ("forward", "forward", "left"):
        for cb in s.commands[name]._impl.trigger_cb:  # what a hotkey press runs
            cb(None)
        settle(s)
    assert s.teleop_steps == 3 and len(s.teleop.path) == 4
    assert {"/teleop/path", "/teleop/robot"} <= nodes(s)
    assert s.tele_img.image.shape[1] == 2 * (views.TILE_PX + views.PAD_PX) + views.PAD_PX  # imagined | real
    assert s.teleop.pose[0] > 1.5  # moved forward about two spacing units
    for cb in s.commands["reset"]._impl.trigger_cb:
        cb(None)
    assert s.teleop is None and "/teleop/path" not in nodes(s)


def test_rollouts_in_three_modes_and_export(tab):
    s = tab
    s.ro_mode.value = "dataset replay"
    for _ in range(3):
        press(s.ro_step_btn)
        settle(s)
    rec = s.rollout_log[-1]
    assert rec["step"] == 3 and rec["ate"] == pytest.approx(0.0, abs=1e-9)  # replay is the recorded path
    assert "ATE 0.000" in s.ro_md.content and {"/rollout/path", "/rollout/robot"} <= nodes(s)
    for mode in ("imagined (paper)", "closed loop (simulator)"):
        s.ro_mode.value = mode  # resets the rollout
        assert s.rollout is None
        press(s.ro_step_btn)
        settle(s)
        assert s.rollout.config.mode == {"imagined (paper)": "imagined", "closed loop (simulator)": "closed_loop"}[mode]
        assert s.rollout_log[-1]["chosen"] is not None and np.isfinite(s.rollout_log[-1]["distance_to_goal_m"])
    press(s.ro_play_btn)
    settle(s)
    assert s.rollout.done and not s.playing  # played to success or budget
    video, js = s.export("gif")
    assert video[:4] == b"GIF8"
    rec = json.loads(js)
    assert rec["kind"] == "rollout" and rec["mode"] == "closed_loop" and len(rec["steps"]) == len(s.rollout_log)
    assert {"candidates", "scores", "chosen", "pose"} <= set(rec["steps"][0]) and "plan" in rec


def test_two_tabs_keep_separate_state(server, tab):
    other = HeadlessClient(server.url)
    try:
        sessions = server.wait_for_sessions(2)
        s2 = next(s for s in sessions if s is not tab)
        settle(s2)
        t1 = tab.obs.t
        plans1 = tab.plan_count
        s2.t_slider.value = min(t1 + 3, s2.t_slider.max)
        settle(s2)
        assert s2.obs.t != t1 and tab.obs.t == t1 and tab.plan_count == plans1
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
        app = ExplorerApp(AppConfig(port=free_port(), checkpoint=ckpt, data=assets["bench"]))
        client = HeadlessClient(app.url)
        try:
            (s,) = app.wait_for_sessions(1)
            settle(s)
            assert expect in s.status.content and "model unavailable" in s.status.content
            assert s.obs is not None and "/world/mesh" in nodes(s)  # the data views still work
            press(s.plan_btn)
            assert "cannot plan" in s.messages[-1]
            s.request_teleop("forward")
            assert "cannot drive" in s.messages[-1]
        finally:
            client.close()
            app.stop()


def test_upstream_gnm_folder_without_depth_semantics_or_scene(tab, assets, tmp_path):
    src = assets["bench"] / "navwm_warehouse"
    name = sorted(p.name for p in src.iterdir() if (p / "traj_data.pkl").is_file())[0]
    dst = tmp_path / "upstream" / "recon" / name
    dst.mkdir(parents=True)
    for f in src.joinpath(name).iterdir():
        if f.is_file() and f.name != "meta.json":  # JPEGs + traj_data.pkl only, as upstream processing writes
            shutil.copy(f, dst / f.name)
    (tmp_path / "upstream" / "data_config.yaml").write_text("recon:\n  metric_waypoint_spacing: 0.25\n")
    s = tab
    s.root_text.value = str(tmp_path / "nowhere")
    press(s.root_btn)
    assert "does not exist" in s.messages[-1]
    s.root_text.value = str(tmp_path / "upstream")
    press(s.root_btn)
    settle(s)
    assert s.obs.world is None and s.obs.traj.depth is None and s.obs.spacing == 0.25
    assert "/world/grid" in nodes(s) and "/world/mesh" not in nodes(s)
    assert "no depth and no semantics" in s.cand_md.content
    s.goal_dd.value = "floor click"
    s._guard(lambda: s.on_scene_click(np.zeros(3), np.array([0.0, 0.0, -1.0])))
    assert "benchmark scene" in s.messages[-1]
    s.ro_mode.value = "closed loop (simulator)"
    press(s.ro_step_btn)
    settle(s)
    assert "benchmark scene" in s.messages[-1] or "goal" in s.messages[-1]
