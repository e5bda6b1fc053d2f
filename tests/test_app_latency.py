"""The explorer's plan path of issue 15 (bench/app.py times it): the chosen candidate goes to the page
before everything else, the observation is VAE-encoded once per selection, the scene renders beside
the drawing, a plan's networks switch to the free cores, and none of it changes what is planned
(the staged app plan equals a plain `navwm.explore.decide` call, bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app import scheduling
from app.main import AppConfig, parse_args
from app.panels.plan import PlanPanel
from app.resources import intrinsics_of
from app.testing import free_port, make_tiny_benchmark, make_tiny_checkpoint, served_tab
from navwm.explore import decide

WAIT = 90.0


@pytest.fixture(scope="module")
def tab(tmp_path_factory):
    d = tmp_path_factory.mktemp("latency")
    # One thread in a plan too, so that the plain decision below runs the very same kernels (torch may
    # split a reduction differently on 2 threads; the app's choice, evaluation is not affected).
    cfg = AppConfig(port=free_port(), checkpoint=make_tiny_checkpoint(d / "ckpt"), data=make_tiny_benchmark(d / "bench"),
                    precision="float32", threads=1, plan_threads=1)  # fmt: skip
    with served_tab(cfg, WAIT) as s:
        s.tabs.plan.auto_cb.value = False
        assert s.wait_idle(WAIT)
        yield s


def settle(s) -> None:
    assert s.wait_idle(WAIT), "the tab's workers did not finish"


def plan(s) -> None:
    n = s.tabs.plan.plan_count
    s.tabs.plan.plan_btn.value = False  # the click
    settle(s)
    assert s.tabs.plan.plan_count == n + 1 and not s.errors


def nodes(s) -> set[str]:
    return set(s.client.scene._handle_from_node_name)


def test_chosen_candidate_first_and_the_plan_equals_a_plain_decision(tab, monkeypatch):
    s = tab
    first = []
    show_first = PlanPanel._show_first

    def spy(self, d, *args):  # what the page holds once the chosen candidate is out
        show_first(self, d, *args)
        first.append((d.chosen, d.ready.copy(), d.depth, {n for n in nodes(s) if n.startswith("/plan/")}))

    monkeypatch.setattr(PlanPanel, "_show_first", spy)
    s.tabs.plan.seed_num.value = 5
    plan(s)
    v, t = s.plan, s.tabs.plan.last_plan_ms
    k, n = v.candidates.shape[:2]
    (chosen, ready, depth, shown), = first
    assert chosen == v.chosen and ready.sum() == 1 and ready[chosen]
    assert depth is None and v.depth is not None  # world reasoning came after the chosen frames
    assert {f"/plan/imagined/c{chosen}_{j}" for j in range(n)} <= shown
    assert not any(name.startswith(("/plan/cand_", "/plan/imagined/c")) and not name.startswith((f"/plan/cand_{chosen}", f"/plan/imagined/c{chosen}_"))
                   for name in shown)  # fmt: skip
    assert all(f"/plan/imagined/c{i}_{j}" in nodes(s) for i in range(k) for j in range(n))
    assert 0 < t["chosen_sent"] <= t["sent"]
    # Nothing of the fast path changes the plan: a plain decision on the same inputs is identical.
    ref = decide(s.res.predictor(), v.obs.context, v.obs.obs, v.goal.image, s.tabs.plan.settings(), v.obs.spacing)
    assert ref.chosen == v.chosen
    for name in ("candidates", "scores", "frames", "depth", "semantic", "prior_frames"):
        np.testing.assert_array_equal(getattr(v, name), getattr(ref, name), err_msg=name)
    # The scene rendered in the background is the scene at every candidate pose.
    poses = np.concatenate([v.world_xy.reshape(-1, 2), v.world_yaw.reshape(-1, 1)], axis=1)
    sim = v.obs.world.renderer.render(poses, intrinsics_of(v.obs.traj)).rgb
    np.testing.assert_array_equal(v.sim_frames, sim.reshape(k, n, *sim.shape[1:]))


def test_observation_is_encoded_once_per_selection(tab):
    s = tab
    obs = s.tabs.observe
    plan(s)
    base = s.tabs.plan.encodes
    for seed in (1, 2):  # re-plans of the same selection with other settings reuse its encoding
        s.tabs.plan.seed_num.value = seed
        plan(s)
    assert s.tabs.plan.encodes == base and s.tabs.plan.last_plan_ms["encode"] == 0.0
    assert "encoded when selected" in s.tabs.plan.latency_md.content and "1 torch thread" in s.tabs.plan.latency_md.content
    obs.t_slider.value = int(obs.t_slider.value) + 1  # a new observation is encoded as it is selected ...
    settle(s)
    assert s.tabs.plan.encodes == base + 1
    plan(s)  # ... so the click after it does not encode again
    assert s.tabs.plan.encodes == base + 1
    obs.goal_offset.value = int(obs.goal_offset.value) + 2  # a new goal image: encoded once more
    settle(s)
    plan(s)
    assert s.tabs.plan.encodes == base + 2 and s.plan.goal.label == s.goal.label


def test_torch_threads_switches_to_free_cores_only_and_back(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setattr(scheduling, "running_elsewhere", lambda: 0)
    with scheduling.torch_threads(2) as n:
        assert torch.get_num_threads() == n == 2
    assert torch.get_num_threads() == before
    monkeypatch.setattr(scheduling, "running_elsewhere", lambda: 5)  # a busy machine: no extra threads
    assert scheduling.free_threads(4) == 1
    monkeypatch.undo()  # the real running_elsewhere, on made-up readings of (machine, this process)
    readings = iter([(4, 1), (3, 2), (5, 1)])  # this process's websocket thread ran in the second one only
    monkeypatch.setattr(scheduling, "_running_now", lambda: next(readings))
    assert scheduling.running_elsewhere() == 1  # the fewest: one other process runs in every reading
    monkeypatch.setattr(scheduling, "running_elsewhere", lambda: None)  # unknown (no /proc): as asked
    assert scheduling.free_threads(3) == 3 and scheduling.free_threads(0) == 1
    with scheduling.torch_threads(None):
        assert torch.get_num_threads() == before


def test_running_elsewhere_reads_this_machine():
    n = scheduling.running_elsewhere()
    assert n is None or (isinstance(n, int) and n >= 0)


def test_plan_threads_and_gil_interval_options():
    assert parse_args(["--plan-threads", "1"]).plan_threads == 1
    with pytest.raises(ValueError, match="plan_threads"):
        AppConfig(plan_threads=-1)
    with pytest.raises(ValueError, match="gil_switch_s"):
        AppConfig(gil_switch_s=0.0)


def test_cached_prop_hints_equal_visers_own(tab):
    """app.viser_patch: every handle the app has made reads the hints viser itself would evaluate."""
    from typing import get_type_hints

    from app.viser_patch import cache_prop_hints, prop_hints

    assert cache_prop_hints()  # installed by ExplorerApp, idempotent
    handles = list(tab.client.scene._handle_from_node_name.values()) + [tab.tabs.plan.chart, tab.tabs.plan.view_img, tab.tabs.plan.seed_num]
    kinds = {type(h._impl.props) for h in handles}
    assert len(kinds) >= 6  # frames, splines, spheres, labels, frustums, point clouds, GUI controls
    for h in handles:
        cls = type(h._impl.props)
        assert h._prop_hints is prop_hints(cls) and h._prop_hints == get_type_hints(cls)


def test_teleop_renders_and_reanchors_ahead_without_changing_a_frame(tab):
    """Teleop (issue 15): the scene view rendered beside the imagination, the re-anchoring every
    `horizon` steps done right after the frame is sent; the frames equal a plain TeleopSession's."""
    s = tab
    tele = s.tabs.teleop
    tele.request("reset")
    settle(s)
    p, o = s.res.predictor(), s.obs
    steps, seed = int(s.tabs.plan.steps_slider.value), int(s.tabs.plan.seed_num.value)
    n = p.cfg.frames.horizon + 2  # across one re-anchoring
    for _ in range(n):
        tele.request("forward")
        settle(s)
    assert tele.teleop_steps == n and not s.errors
    ref = p.teleop(o.context, o.obs, spacing=o.spacing, steps=steps)
    for i, frame in enumerate(tele.teleop_frames):
        np.testing.assert_array_equal(frame, ref.imagine((1.0, 0.0, 0.0), seed=seed + 1 + i), err_msg=f"step {i + 1}")
    np.testing.assert_allclose(np.asarray(tele.teleop.path), np.asarray(ref.path))
    tele.request("reset")
    settle(s)


def test_teleop_runs_on_the_plan_threads_and_reanchors_before_the_next_action(tab, monkeypatch):
    """A teleop frame's networks run on --plan-threads (the free cores), its re-anchoring is done by
    the time the job ends, and the frames match a one-thread TeleopSession's (torch may split a
    reduction differently on two threads: a rounding step at most, float32)."""
    import os

    s = tab
    tele = s.tabs.teleop
    monkeypatch.setattr(s.app.config, "plan_threads", 2)
    monkeypatch.setattr(scheduling, "running_elsewhere", lambda: 0)  # the cores are free, whatever runs beside the test
    monkeypatch.setattr(scheduling, "_last_reading", (-float("inf"), None))
    tele.request("reset")
    settle(s)
    p, o = s.res.predictor(), s.obs
    steps, seed = int(s.tabs.plan.steps_slider.value), int(s.tabs.plan.seed_num.value)
    h = p.cfg.frames.horizon
    for i in range(h + 2):
        tele.request("forward")
        settle(s)
        assert tele.teleop.since_anchor == (i + 1) % h  # after the h-th frame the next anchor is already there
    assert tele.teleop_threads == min(2, len(os.sched_getaffinity(0))) and "torch thread" in tele.tele_md.content and not s.errors
    before = torch.get_num_threads()
    ref = p.teleop(o.context, o.obs, spacing=o.spacing, steps=steps)
    for i, frame in enumerate(tele.teleop_frames):
        d = np.abs(frame.astype(int) - ref.imagine((1.0, 0.0, 0.0), seed=seed + 1 + i).astype(int))
        assert d.max() <= 1 and d.mean() < 0.01, f"step {i + 1}"
    assert torch.get_num_threads() == before  # the app's count is back after each frame
    tele.request("reset")
    settle(s)


def test_teleop_session_prepare_is_the_anchoring_imagine_does():
    """TeleopSession.prepare / pose_after: the same frames whether the caller re-anchors ahead or not."""
    import tempfile
    from pathlib import Path

    from navwm.inference import Predictor

    with tempfile.TemporaryDirectory() as d:
        p = Predictor.from_pretrained(make_tiny_checkpoint(Path(d) / "ckpt"))
    rng = np.random.default_rng(0)
    sz, m = p.cfg.frames.image_size, p.cfg.frames.context
    ctx, obs = rng.integers(0, 256, (m, sz, sz, 3), dtype=np.uint8), rng.integers(0, 256, (sz, sz, 3), dtype=np.uint8)
    a, b = p.teleop(ctx, obs, steps=1), p.teleop(ctx, obs, steps=1)
    for i in range(p.cfg.frames.horizon + 2):
        act = (1.0, 0.0, 0.1 * i)
        pose = b.pose_after(act)
        due = b.anchor_due
        assert b.prepare() == due and not b.anchor_due
        fb = b.imagine(act, seed=i)
        np.testing.assert_array_equal(a.imagine(act, seed=i), fb)
        np.testing.assert_array_equal(b.pose, pose)
    with pytest.raises(ValueError, match="teleop action"):
        b.pose_after((1.0, np.nan, 0.0))
