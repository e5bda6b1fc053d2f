"""A seeded GUI fuzz of the explorer over two tabs (issue 17).

Tab A gets what a buggy page or a hostile script can send: over the websocket (GuiUpdateMessage,
button holds, command triggers, scene clicks) any value viser's own casting lets through, far
outside the page's slider limits and dropdown lists, paths outside the allowed roots, hostile data
folders (refused pickle, meta.json list, 100000^2 camera, named-pipe frame); and, driven straight into
the server-side handlers, values of the wrong type (None, NaN, lists, bytes). Tab B meanwhile is used
normally, and every one of its events is timed.

What must hold: no exception escapes into the server (no `Session.errors`, no traceback printed,
no thread dying), tab B answers every event within 2 s, B's state never changes through A, and
the server's RSS stays bounded.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest
from viser import _messages

from app.main import AppConfig, ExplorerApp
from app.testing import HeadlessClient, free_port, make_hostile_folder, make_tiny_benchmark, make_tiny_checkpoint

SEED = 17
N_EVENTS = 1100  # tab A; tab B adds its own
ANSWER_S = 2.0
RSS_GROWTH_MB = 600

SLIDERS = ("t_slider", "goal_offset", "goal_frame", "k_slider", "steps_slider", "seed_num", "cand_slider", "ro_execute", "timeline",
           "view_step")
DROPDOWNS = ("root_dd", "dataset_dd", "split_dd", "traj_dd", "goal_dd", "goal_traj_dd", "policy_dd", "scorer_dd", "ro_mode",
             "ro_memory", "ro_approach", "control_dd", "ckpt_dd", "other_dd")
CHECKBOXES = ("frustums_cb", "auto_cb")
BUTTONS = ("plan_btn", "root_btn", "ro_step_btn", "ro_play_btn", "ro_pause_btn", "ro_reset_btn", "tele_reset", "export_gif",
           "compare_btn")
WRONG_TYPES = (None, "abc", "12", float("nan"), float("inf"), [1, 2], {"a": 1}, b"\x00", 3.7, -2**70, True)


def control(s, name: str):
    """The GUI handle `name` of whichever panel of session `s` owns it (app/panels/)."""
    for panel in vars(s.tabs).values():
        if hasattr(panel, name):
            return getattr(panel, name)
    raise AttributeError(f"no panel of the session has a control {name!r}")


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS:")) / 1024


def encode(msg) -> bytes:
    return msgspec.msgpack.encode(msg.as_serializable_dict())


def wait_for(cond, timeout: float) -> float:
    """Seconds until `cond()` held; raises AssertionError after `timeout`."""
    t0 = time.perf_counter()
    while not cond():
        assert time.perf_counter() - t0 < timeout, "condition not reached in time"
        time.sleep(0.002)
    return time.perf_counter() - t0


def queued(s, before: int) -> bool:
    return s.events > before


@pytest.mark.slow
def test_seeded_gui_fuzz_over_two_tabs(tmp_path, capfd):
    bench = make_tiny_benchmark(tmp_path / "bench")
    hostile = tmp_path / "allowed" / "hostile"
    names = make_hostile_folder(hostile, bench)
    app = ExplorerApp(AppConfig(port=free_port(), checkpoint=make_tiny_checkpoint(tmp_path / "ckpt"), data=bench,
                                extra_data=(hostile,), allow_roots=(tmp_path / "allowed",)))  # fmt: skip
    thread_errors = []
    old_hook = threading.excepthook
    threading.excepthook = lambda args: thread_errors.append(repr(args.exc_value))
    ca = HeadlessClient(app.url)
    (sa,) = app.wait_for_sessions(1)
    cb = HeadlessClient(app.url)
    sb = next(s for s in app.wait_for_sessions(2) if s is not sa)
    try:
        assert sa.wait_idle(60) and sb.wait_idle(60)
        b_root, b_options = sb.tabs.observe.root_dd.value, tuple(sb.tabs.observe.root_dd.options)
        rng = np.random.default_rng(SEED)
        paths = [str(hostile), str(hostile / "hostile"), str(hostile / "hostile" / names["codec"]), "/etc", "/proc/self",
                 "~", "x" * 5000, "", str(tmp_path / "allowed" / ".." / "bench"), str(bench)]  # fmt: skip
        counts = {"ws": 0, "direct": 0, "b": 0}
        b_answers: list[float] = []
        rss0 = rss_mb()

        def ws(handle, value):
            ca.send(encode(_messages.GuiUpdateMessage(uuid=handle._impl.uuid, updates={"value": value})))

        def a_event() -> None:
            r = rng.random()
            if r < 0.30:  # a slider far outside its page range (ints: what viser's cast lets through)
                h = control(sa, SLIDERS[rng.integers(len(SLIDERS))])
                v = [int(rng.integers(-5, 70)), -1000000, -10, 0, 1, 100000, 10**9, 2**31, -(2**62)][rng.integers(9)]
                ws(h, v)
            elif r < 0.50:  # a dropdown value the page never offered, or an offered one
                h = control(sa, DROPDOWNS[rng.integers(len(DROPDOWNS))])
                opts = list(h.options)
                v = [opts[rng.integers(len(opts))], "nope", "/etc", "", "../..", "💥" * 50, str(hostile), 7][rng.integers(8)]
                ws(h, str(v))
            elif r < 0.55:
                ws(control(sa, CHECKBOXES[rng.integers(2)]), bool(rng.integers(2)))
            elif r < 0.62:  # type a path (maybe hostile, maybe outside the allowed roots), then open it
                ws(sa.tabs.observe.root_text, paths[rng.integers(len(paths))])
                ws(sa.tabs.observe.root_btn, True)
            elif r < 0.74:  # buttons, held teleop keys, command-palette hotkeys
                k = rng.integers(3)
                if k == 0:
                    ws(control(sa, BUTTONS[rng.integers(len(BUTTONS))]), True)
                elif k == 1:
                    btn = list(sa.tabs.teleop.tele_btns.values())[rng.integers(len(sa.tabs.teleop.tele_btns))]
                    ca.send(encode(_messages.GuiButtonHoldMessage(uuid=btn._impl.uuid, frequency=8.0)))
                else:
                    cmd = list(sa.commands.values())[rng.integers(len(sa.commands))]
                    ca.send(encode(_messages.CommandTriggerMessage(uuid=cmd._impl.uuid)))
            elif r < 0.80:  # scene clicks from anywhere in any direction (viser itself asserts a ray is there)
                origin = tuple(map(float, rng.normal(0, 30, 3)))
                direction = [(0.0, 0.0, -1.0), (0.0, 0.0, 0.0), tuple(map(float, rng.normal(0, 1, 3)))][rng.integers(3)]
                ca.send(encode(_messages.ScenePointerMessage(event_type="click", ray_origin=origin, ray_direction=direction,
                                                             screen_pos=((0.5, 0.5),), modifier=None)))  # fmt: skip
            elif r < 0.83:  # a click event whose rays are missing or garbage, straight into the scene callback
                bad = WRONG_TYPES[rng.integers(len(WRONG_TYPES))]
                for entry in list(sa.client.scene._scene_pointer_cb):
                    entry.callback(SimpleNamespace(ray_origin=bad, ray_direction=(0.0, 0.0, -1.0), client=sa.client))
                counts["direct"] += 1
                return
            else:  # a value of the wrong type straight into a handler (as if viser had not cast it)
                name = (SLIDERS + DROPDOWNS + CHECKBOXES)[rng.integers(len(SLIDERS + DROPDOWNS + CHECKBOXES))]
                h = control(sa, name)
                assert sa.wait_idle(60)  # only this event's own handlers see the wrong type
                typed = h._impl.value
                h._impl.value = WRONG_TYPES[rng.integers(len(WRONG_TYPES))]
                for fn in list(h._impl.update_cb):
                    fn(SimpleNamespace(client=sa.client, client_id=sa.client.client_id, target=h))
                # viser casts every websocket value to the control's type, so a wrong type lives only as
                # long as this event: once handled, put the typed value back if no handler did.
                assert sa.wait_idle(60)
                if type(h._impl.value) is not type(typed):
                    h._impl.value = typed
                counts["direct"] += 1
                return
            counts["ws"] += 1

        def b_event() -> None:
            """Ordinary use of tab B, timed from the send to its visible answer."""
            before_events = sb.events
            if rng.random() < 0.7:
                t_new = int(rng.integers(0, sb.tabs.observe.t_slider.max + 1))
                if t_new == sb.obs.t:
                    t_new = (t_new + 1) % (sb.tabs.observe.t_slider.max + 1)
                cb.send(encode(_messages.GuiUpdateMessage(uuid=sb.tabs.observe.t_slider._impl.uuid, updates={"value": t_new})))
                b_answers.append(wait_for(lambda: sb.obs is not None and sb.obs.t == t_new, 30.0))
            else:
                n = sb.tabs.plan.plan_count
                cb.send(encode(_messages.GuiUpdateMessage(uuid=sb.tabs.plan.plan_btn._impl.uuid, updates={"value": True})))
                b_answers.append(wait_for(lambda: sb.tabs.plan.plan_count > n, 30.0))
            assert queued(sb, before_events)
            counts["b"] += 1

        t0 = time.perf_counter()
        for i in range(N_EVENTS):
            a_event()
            if i % 20 == 0:
                b_event()
            time.sleep(float(rng.uniform(0.0, 0.004)))
        assert sa.wait_idle(120) and sb.wait_idle(120)
        fuzz_s = time.perf_counter() - t0
        rss1 = rss_mb()

        # Tab A still works after all that: back to the benchmark, a valid timestep, a plan.
        sa._later("root", sa._selecting(lambda: (sa._set(sa.tabs.observe.root_dd, value=str(bench)), sa.tabs.observe._on_root())))
        sa._set(sa.tabs.plan.auto_cb, value=True)
        assert sa.wait_idle(60)
        n = sa.tabs.plan.plan_count
        sa.tabs.plan.clicked()
        assert sa.wait_idle(60) and sa.tabs.plan.plan_count > n and sa.obs.traj.directory.parent.parent == bench, sa.messages[-6:]

        total = counts["ws"] + counts["direct"] + counts["b"]
        summary = (f"fuzz: {total} events ({counts['ws']} websocket + {counts['direct']} direct on A, {counts['b']} on B) "
              f"in {fuzz_s:.1f} s; B answered in max {max(b_answers):.2f} s (median {np.median(b_answers):.3f} s); "
              f"RSS {rss0:.0f} -> {rss1:.0f} MB; A said {len(sa.messages)} messages")  # fmt: skip
        assert total >= 1000 and counts["ws"] >= 800
        assert sa.errors == [] and sb.errors == [] and thread_errors == []
        assert max(b_answers) < ANSWER_S, sorted(b_answers)[-5:]
        # Isolation: B's folder list and messages know nothing of A's folders and bad values.
        assert sb.tabs.observe.root_dd.value == b_root and tuple(sb.tabs.observe.root_dd.options) == b_options
        assert not [m for m in sb.messages if "outside" in m or "not one of" in m or "hostile" in m]
        assert rss1 - rss0 < RSS_GROWTH_MB, (rss0, rss1)
        assert any("not one of" in m for m in sa.messages) and any("outside" in m for m in sa.messages)
    finally:
        threading.excepthook = old_hook
        ca.close()
        cb.close()
        app.stop()
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err, (out + err)[-3000:]
    with capfd.disabled():
        print(summary)
