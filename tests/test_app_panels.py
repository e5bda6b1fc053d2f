"""The explorer's second edition without a browser (issue 16; issue 15's app option): one panel per tab,
the first look, the first-person view, the checkpoint picker and compare mode, rollouts as recordings
(timeline, policy <-> user control, the standalone page), and the precision switch."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app import views
from app.main import AppConfig, default_precision, parse_args
from app.panels.observe import first_dataset
from app.session import CHASE_AHEAD_M
from app.testing import free_port, make_tiny_benchmark, make_tiny_checkpoint, served_tab
from app.validate import Refused

WAIT = 90.0


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("panels")
    ckpts = d / "checkpoints"
    return {"bench": make_tiny_benchmark(d / "bench"), "ckpt": make_tiny_checkpoint(ckpts / "navwm"),
            "other": make_tiny_checkpoint(ckpts / "navwm_seed1", seed=1), "dir": d}  # fmt: skip


@pytest.fixture(scope="module")
def tab(assets):
    with served_tab(AppConfig(port=free_port(), checkpoint=assets["ckpt"], data=assets["bench"], precision="float32"), WAIT) as s:
        yield s


def settle(s) -> None:
    assert s.wait_idle(WAIT), "the tab's workers did not finish"


def nodes(s) -> set[str]:
    return set(s.client.scene._handle_from_node_name)


def test_first_dataset_prefers_a_seen_family():
    assert first_dataset(["navwm_forest", "navwm_office", "navwm_park"]) == "navwm_office"
    assert first_dataset(["navwm_forest", "navwm_street"]) == "navwm_street"
    assert first_dataset(["recon", "scand"]) == "recon"


def test_precision_default_follows_the_cpu_flags(tmp_path):
    (tmp_path / "amx").write_text("flags : fpu sse amx_bf16 amx_tile\n")
    (tmp_path / "old").write_text("flags : fpu sse avx2\n")
    assert default_precision(tmp_path / "amx") == "bfloat16" and default_precision(tmp_path / "old") == "float32"
    assert parse_args(["--precision", "float32"]).precision == "float32"
    with pytest.raises(ValueError, match="precision"):
        AppConfig(precision="float16")


def test_k_controls_are_sized_from_the_checkpoint(tab):
    k = tab.model.predictor().cfg.trajectory.num_anchors
    assert tab.tabs.plan.k_slider.max == k and tab.tabs.plan.cand_slider.max == k - 1 and tab.tabs.plan.k_slider.value == k


def test_first_look_labels_chosen_and_selected_only_and_a_legend(tab):
    s = tab
    settle(s)
    v = s.plan
    assert v is not None and v.chosen is not None
    labels = {n for n in nodes(s) if n.startswith("/plan/label_")}
    sel = int(s.tabs.plan.cand_slider.value)
    assert labels == {f"/plan/label_{k}" for k in {v.chosen, sel}}
    html = s.tabs.plan.legend_html.content
    assert all(f"c{k}" in html for k in s.tabs.plan.shown(v)) and html.count("<span") == len(s.tabs.plan.shown(v))
    # Selecting another candidate moves its label.
    other = (v.chosen + 1) % len(v.candidates)
    s.tabs.plan.cand_slider.value = other
    settle(s)
    assert {n for n in nodes(s) if n.startswith("/plan/label_")} == {f"/plan/label_{v.chosen}", f"/plan/label_{other}"}


def test_chase_and_birds_eye_cameras_follow_the_robot(tab):
    s = tab
    settle(s)
    look, pos = s.camera_target(s.obs.pose)
    assert np.hypot(*(look[:2] - s.obs.pose[:2])) == pytest.approx(CHASE_AHEAD_M)
    assert pos[2] < 5.0  # close behind the robot, not a far overview
    s._later("camera", lambda: s._on_camera("bird's-eye"))
    settle(s)
    look_b, pos_b = s.camera_target(s.obs.pose)
    assert pos_b[2] > 10.0
    t0 = time.time()
    while not np.allclose(s.client.camera.position, pos_b, atol=0.05):
        assert time.time() - t0 < 10, "the bird's-eye camera was not applied"
        time.sleep(0.05)
    s._later("camera", lambda: s._on_camera("chase"))
    settle(s)


def test_first_person_view_is_nearest_upscaled_with_projected_paths(tab):
    s = tab
    settle(s)
    v = s.plan
    size = v.obs.obs.shape[0]
    for width in (360, 720):
        img = s.tabs.plan.view_image(v, v.chosen, 1, width)
        f = max(1, width // (3 * size))
        assert img.shape[1] == 3 * f * size
        # The imagined tile is the decoded frame repeated f x f: nearest, not blurred.
        tile = img[:f * size, f * size : 2 * f * size]
        np.testing.assert_array_equal(tile[::f, ::f], views.as_tile(v.frames[v.chosen, 0], size))
    # The observation tile carries the paths (a straight 4-unit path ahead: the tiny model's own are ~0 long).
    import dataclasses

    from app.resources import intrinsics_of

    n = v.candidates.shape[1]
    ahead = np.zeros_like(v.candidates)
    ahead[:, :, 0] = np.linspace(1.0, 4.0, n)[None]
    img = s.tabs.plan.view_image(dataclasses.replace(v, candidates=ahead), v.chosen, 1, 360)
    f = max(1, 360 // (3 * size))
    assert (img[: f * size, : f * size] != views.upscale(v.obs.obs, f)).any()
    px = views.project_ground(np.array([[2.0, 0.0], [-1.0, 0.0]]), intrinsics_of(v.obs.traj), 0.5)
    assert np.isfinite(px[0]).all() and not np.isfinite(px[1]).any()  # behind the camera: not drawn


def test_checkpoint_picker_switches_and_refuses_outside_roots(tab, assets, tmp_path):
    s = tab
    m = s.tabs.models
    assert str(assets["other"]) in m.ckpt_dd.options  # found in the checkpoint root
    with pytest.raises(Refused, match="outside"):
        s.app.allowed_checkpoint(str(tmp_path))
    m.ckpt_text.value = str(tmp_path)
    m.ckpt_btn.value = False
    settle(s)
    assert "outside" in s.messages[-1] and s.model.checkpoint == assets["ckpt"]
    m.ckpt_dd.value = str(assets["other"])
    settle(s)
    assert s.model.checkpoint == assets["other"] and s.plan is not None and s.plan.checkpoint == str(assets["other"])
    m.ckpt_dd.value = str(assets["ckpt"])
    settle(s)
    assert s.model.checkpoint == assets["ckpt"]


def test_compare_mode_shows_two_checkpoints_side_by_side(tab, assets):
    s = tab
    m = s.tabs.models
    m.other_dd.value = str(assets["other"])
    m.compare_btn.value = False
    settle(s)
    v = m.compare_view
    assert v is not None and v.checkpoint == str(assets["other"])
    assert any(n.startswith("/compare/cand_") for n in nodes(s))
    assert "navwm_seed1" in m.compare_md.content and "navwm**" in m.compare_md.content
    assert m.compare_img.image.shape[0] > 2 * 96  # two rows: one per checkpoint


def test_recording_scrubs_back_to_the_first_decision_and_switches_control(tab):
    s = tab
    ro = s.tabs.rollout
    ro.request("reset")
    for _ in range(3):
        ro.ro_step_btn.value = False
        settle(s)
    assert len(ro.rollout_log) == 3 and ro.timeline.max == 2 and ro.timeline.value == 2
    first = ro.rollout_log[0]
    assert first["chosen"] is not None and first["control"] == "policy"
    ro.timeline.value = 0
    settle(s)
    assert "recorded step 0 of 2" in ro.ro_md.content
    assert all(f"/rollout/decision/c{k}" in nodes(s) for k in range(len(first["world_xy"])))
    # Hand control to the user mid-rollout, move, hand it back.
    ro.control_dd.value = "user"
    settle(s)
    assert ro.user_btns["forward"].visible
    pose = ro.rollout.pose.copy()
    ro.user_btns["forward"].value = False
    settle(s)
    assert len(ro.rollout_log) == 4 and ro.rollout_log[-1]["control"] == "user" and "world_xy" not in ro.rollout_log[-1]
    assert np.hypot(*(ro.rollout.pose[:2] - pose[:2])) > 0.05
    ro.ro_step_btn.value = False  # refused while the user drives
    settle(s)
    assert len(ro.rollout_log) == 4 and "user is in control" in s.messages[-1]
    ro.control_dd.value = "policy"
    settle(s)
    ro.ro_step_btn.value = False
    settle(s)
    assert len(ro.rollout_log) == 5 and ro.rollout_log[-1]["control"] == "policy"
    page = ro.export_page()
    assert b"navwm-recording" in page and b"playbackPath" in page and len(page) > 100_000
    assert s.errors == []


def test_a_click_on_a_candidate_in_3d_selects_it_and_moves_its_label(tab):
    """viser has no hover events: each candidate's end knob and imagined frames take clicks instead."""
    s = tab
    settle(s)
    v = s.plan
    other = next(k for k in s.tabs.plan.shown(v) if k != v.chosen)
    knob = s.client.scene._handle_from_node_name[f"/plan/end_{other}"]
    assert knob._impl.click_cb, "the candidate's knob takes no clicks"
    knob._impl.click_cb[0].callback(None)  # what viser calls when the page reports a click on the node
    settle(s)
    assert int(s.tabs.plan.cand_slider.value) == other
    assert {n for n in nodes(s) if n.startswith("/plan/label_")} == {f"/plan/label_{v.chosen}", f"/plan/label_{other}"}
    frustum = s.client.scene._handle_from_node_name[f"/plan/imagined/c{v.chosen}_0"]
    frustum._impl.click_cb[0].callback(None)
    settle(s)
    assert int(s.tabs.plan.cand_slider.value) == v.chosen and s.errors == []


def test_a_rollout_switches_between_imagination_and_reality_at_the_same_pose(tab):
    s = tab
    ro = s.tabs.rollout
    ro.request("reset")
    s._set(ro.ro_mode, value="imagined (paper)")
    ro.views_dd.value = "imagination"
    settle(s)
    assert not ro.views_dd.disabled  # a benchmark scene and a world model: both kinds of views
    for _ in range(2):
        ro.ro_step_btn.value = False
        settle(s)
    pose = ro.rollout.pose.copy()
    ro.views_dd.value = "reality"
    settle(s)
    st = ro.rollout
    assert st.config.mode == "closed_loop" and st.switches == [(2, "closed_loop")] and ro.ro_mode.value == "closed loop (simulator)"
    np.testing.assert_array_equal(st.pose, pose)  # the same pose
    o = s.obs
    from app.resources import intrinsics_of

    real = o.world.renderer.render(pose, intrinsics_of(o.traj)).rgb[0]
    np.testing.assert_array_equal(st.history[-1], real)
    ro.ro_step_btn.value = False
    settle(s)
    assert len(ro.rollout_log) == 3 and [r["mode"] for r in ro.rollout_log] == ["imagined", "imagined", "closed_loop"]
    assert "views from reality" in ro.ro_md.content
    ro.views_dd.value = "imagination"
    settle(s)
    ro.ro_step_btn.value = False
    settle(s)
    assert ro.rollout_log[-1]["mode"] == "imagined" and ro.rollout is st and s.errors == []
    # Without a live rollout the switch picks the mode the next one starts in.
    ro.request("reset")
    ro.views_dd.value = "reality"
    settle(s)
    assert ro.ro_mode.value == "closed loop (simulator)" and ro.rollout is None
    s._set(ro.ro_mode, value="imagined (paper)")
    ro.request("reset")


def test_bfloat16_app_plans_like_float32(assets):
    """The precision switch: both settings plan, and agree on the candidates within bfloat16's tolerance."""
    out = {}
    for precision in ("float32", "bfloat16"):
        with served_tab(AppConfig(port=free_port(), checkpoint=assets["ckpt"], data=assets["bench"], precision=precision), WAIT) as s:
            assert s.model.predictor().precision == precision and s.plan is not None and s.errors == []
            out[precision] = s.plan
    a, b = out["float32"], out["bfloat16"]
    np.testing.assert_allclose(a.candidates, b.candidates, atol=0.05)
    assert a.frames.shape == b.frames.shape


def test_the_rollout_memory_menu_reaches_the_rollout(tab):
    """Rollout > Memory: the next rollout remembers contacts (and fuses the goal) as chosen; changing it
    resets the rollout; "off" leaves the planner as it was."""
    s = tab
    ro = s.tabs.rollout
    ro.request("reset")
    s._set(ro.ro_mode, value="closed loop (simulator)")
    chosen = next(n for n in ro.ro_memory.options if n.startswith("contacts (bumps + escape turn"))
    for name, parts in ((chosen, "bumps+escape"), ("contacts + goal tracking", "goal+bumps+escape"),
                        ("contacts + map (route round what was seen)", "bumps+escape+map"), ("off", None)):
        ro.ro_memory.value = name
        settle(s)
        assert ro.rollout is None  # the menu resets the rollout
        ro.ro_step_btn.value = False
        settle(s)
        st = ro.rollout
        assert (st.config.memory.describe() if st.config.memory else None) == parts
        assert (st.memory is not None) == (parts is not None) and s.errors == []
    s._set(ro.ro_mode, value="imagined (paper)")
    ro.request("reset")


def test_the_rollout_approach_menu_reaches_the_planner(tab):
    """Rollout > Approach: "chosen" (the default) plans the next rollout with navwm.eval.planner.CHOSEN_LOOP's
    settings (without the goal verifier where the checkpoint has none), "plain" without them; changing it resets
    the rollout."""
    from navwm.eval.planner import CHOSEN_LOOP

    s = tab
    ro = s.tabs.rollout
    ro.request("reset")
    assert ro.ro_approach.value.startswith("chosen")
    s._set(ro.ro_mode, value="closed loop (simulator)")
    has_verifier = s.model.predictor().goal_verifier is not None
    for name, chosen in ((next(n for n in ro.ro_approach.options if n.startswith("plain")), False),
                         (next(n for n in ro.ro_approach.options if n.startswith("chosen")), True)):
        ro.ro_approach.value = name
        settle(s)
        assert ro.rollout is None  # the menu resets the rollout
        ro.ro_step_btn.value = False
        settle(s)
        p = ro.rollout.config.planner
        assert (p.near_goal, p.seek_goal) == ((CHOSEN_LOOP["near_goal"], CHOSEN_LOOP["seek_goal"]) if chosen else (0.0, 0.0))
        assert p.verify_goal == (chosen and has_verifier) and s.errors == []
    s._set(ro.ro_mode, value="imagined (paper)")
    ro.request("reset")


def test_the_plan_tab_defaults_to_the_shipped_planners_scorer_where_the_checkpoint_has_it():
    """A checkpoint with its critic and foresight weights plans by `foresight` by default (the scorer the
    report's rollouts use); without them, by the paper's `latent_intent`; a baseline without a world model
    by its intent prior."""
    from app.panels.plan import planner_options
    from app.resources import Capabilities

    full = Capabilities(head="anchor", proposals=True, anchors=True, world_model=True, reasoning=True, semantic_mode="classes",
                        goal_head=True, foresight=True)
    _, scorers, default = planner_options(full)
    assert default == "foresight" and "latent_intent" in scorers
    no_critic = Capabilities(head="anchor", proposals=True, anchors=True, world_model=True, reasoning=True, semantic_mode="classes")
    assert planner_options(no_critic)[2] == "latent_intent"
    no_wm = Capabilities(head="gmm", proposals=True, anchors=False, world_model=False, reasoning=True, semantic_mode="classes", foresight=True)
    assert planner_options(no_wm)[1:] == (("intent",), "intent")
