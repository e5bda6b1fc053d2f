"""The explorer against bad values, bad files and bad serving options (issue 17): every one gets a
message in its own tab (or one CLI line), none raises into viser, and no tab waits on another's."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import threading
import time

import numpy as np
import pytest

from app import safeio
from app.main import AppConfig, ExplorerApp, choose_port, main, resolve_host, url_for
from app.scheduling import Cancelled, FairLock, cancellable, install_cancel_hooks
from app.testing import HeadlessClient, free_port, make_hostile_folder, make_tiny_benchmark, make_tiny_checkpoint
from app.validate import Refused, camera_of_meta, clamp_int, choice, int_in, meta_dict, vector3
from navwm.data.gnm import GNMFormatError

WAIT = 60.0


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("rel")
    bench = make_tiny_benchmark(d / "bench")
    names = make_hostile_folder(d / "hostile", bench)
    codec_root = d / "allowed" / "codec_root"
    make_hostile_folder(codec_root, bench, dataset="ds")
    for kind in ("metalist", "bigcam", "pipe"):  # only the refused pickle left in this root
        shutil.rmtree(codec_root / "ds" / names[kind])
    return {"bench": bench, "ckpt": make_tiny_checkpoint(d / "ckpt"), "hostile": d / "hostile", "names": names,
            "allowed": d / "allowed", "dir": d}  # fmt: skip


@contextlib.contextmanager
def served(assets, n_tabs=1, **kw):
    cfg = dict(port=free_port(), checkpoint=assets["ckpt"], data=assets["bench"], extra_data=(assets["hostile"],),
               allow_roots=(assets["allowed"],))  # fmt: skip
    cfg.update(kw)
    app = ExplorerApp(AppConfig(**cfg))
    clients = [HeadlessClient(app.url) for _ in range(n_tabs)]
    try:
        sessions = app.wait_for_sessions(n_tabs)
        for s in sessions:
            assert s.wait_idle(WAIT)
        yield app, clients, sorted(sessions, key=lambda s: s.client.client_id)
    finally:
        for c in clients:
            c.close()
        app.stop()


def settle(s) -> None:
    assert s.wait_idle(WAIT), "tab did not finish"


def send(client, s, handle, value) -> None:
    """Send `value` for `handle` over the websocket as a page would, and wait until the tab handled it."""
    n = s.events
    client.send_gui_update(handle, value)
    t0 = time.time()
    while s.events == n:
        assert time.time() - t0 < 10, f"the server never queued the update of {handle.label}"
        time.sleep(0.005)
    settle(s)


# ---------------------------------------------------------------------------------------------- pure helpers


def test_validate_clamps_and_refuses():
    assert clamp_int(100000, 1, 32, "Flow steps") == (32, "Flow steps 100000 is outside 1..32: using 32")
    assert clamp_int(-10, 1, 60, "Goal offset")[0] == 1 and clamp_int(7.6, 1, 60, "x") == (8, None)
    for bad in (None, "12", float("nan"), float("inf"), True, [1]):
        with pytest.raises(Refused):
            clamp_int(bad, 0, 10, "x")
    with pytest.raises(Refused, match="outside"):
        int_in(-1000000, 0, 5, "frame")
    assert choice("a", ("a", "b"), "Mode") == "a"
    with pytest.raises(Refused, match="not one of"):
        choice("nope", ("a", "b"), "Mode")
    assert meta_dict([1, 2]) == {} and meta_dict({"a": 1}) == {"a": 1}
    big = {"camera": {"width": 100000, "height": 100000, "fx": 5e4, "fy": 5e4, "cx": 5e4, "cy": 5e4}}
    cam, why = camera_of_meta(big, (32, 32))
    assert cam is None and "outside" in why
    ok = {"camera": {"width": 32, "height": 32, "fx": 16.0, "fy": 16.0, "cx": 16.0, "cy": 16.0}}
    assert camera_of_meta(ok, (32, 32))[0].width == 32 and camera_of_meta(ok, (64, 64))[0] is None
    assert camera_of_meta([1], (32, 32)) == (None, "")
    with pytest.raises(Refused):
        vector3([1.0, float("nan"), 0.0], "ray")


def test_fair_lock_serves_in_arrival_order_and_waiters_can_leave():
    lock, order = FairLock(), []
    lock.acquire()
    threads = []
    for i in range(5):
        t = threading.Thread(target=lambda i=i: (lock.acquire(), order.append(i), lock.release()))
        t.start()
        threads.append(t)
        while lock.waiting < i + 1:  # each one queued before the next starts
            time.sleep(0.001)
    gone = threading.Event()
    leaver = threading.Thread(target=lambda: gone.set() if not lock.acquire(abandon=lambda: True) else None)
    leaver.start()
    leaver.join(5)
    assert gone.is_set()
    lock.release()
    for t in threads:
        t.join(5)
    assert order == [0, 1, 2, 3, 4] and not lock.locked() and lock.waiting == 0
    assert lock.acquire(timeout=0.1) and not lock.acquire(timeout=0.05)
    lock.release()


def test_a_superseded_imagination_stops_between_network_calls(assets):
    from navwm.inference import Predictor

    p = Predictor.from_pretrained(assets["ckpt"])
    assert install_cancel_hooks(p.model) > 5 and install_cancel_hooks(p.model) == len(p.model._navwm_cancel_hooks)
    ctx, obs = np.zeros((p.cfg.frames.context, 32, 32, 3), np.uint8), np.zeros((32, 32, 3), np.uint8)
    calls = []

    def check():
        calls.append(1)
        return len(calls) > 3  # superseded after three network calls

    with pytest.raises(Cancelled), cancellable(check):
        p.predict(ctx, obs, obs, spacing=0.25, imagine=True, steps=32, seed=0)
    assert len(calls) == 4
    out = p.predict(ctx, obs, obs, spacing=0.25, imagine=False, seed=0)  # outside the scope nothing is checked
    assert out.waypoints.shape[0] == p.cfg.trajectory.num_anchors


def test_reads_refuse_pipes_at_once_and_time_out(tmp_path):
    fifo = tmp_path / "3.jpg"
    os.mkfifo(fifo)
    t0 = time.perf_counter()
    with pytest.raises(GNMFormatError, match="not a regular file"):
        safeio.read_file(lambda p: p.read_bytes(), fifo)
    assert time.perf_counter() - t0 < 0.5
    with pytest.raises(GNMFormatError, match="longer than"):
        safeio.timed(lambda: time.sleep(2), "slow.jpg", timeout=0.2)
    with pytest.raises(ZeroDivisionError):
        safeio.timed(lambda: 1 / 0, "x")


# ---------------------------------------------------------------------------------------------- GUI values


def test_out_of_range_values_over_the_websocket_are_clamped_or_refused_in_the_tab(assets):
    with served(assets, n_tabs=1) as (app, (client,), (s,)):
        t = s.obs.t
        send(client, s, s.tabs.plan.steps_slider, 100000)  # the page's slider stops at 32
        assert s.tabs.plan.steps_slider.value == 32 and any("Flow steps 100000 is outside 1..32" in m for m in s.messages)
        assert s.plan is not None and s.tabs.plan.plan_count >= 2
        send(client, s, s.tabs.observe.goal_offset, -1000000)
        assert s.goal.index == t + 1 and s.tabs.observe.goal_offset.value == 1 and "outside 1..60" in " ".join(s.messages[-3:])
        send(client, s, s.tabs.observe.goal_offset, 12)
        send(client, s, s.tabs.observe.goal_offset, -10)  # used to become frame t - 10 = "frame -6" = frame T - 6
        assert s.goal.index == t + 1 and s.goal.label == f"frame {t + 1}"
        send(client, s, s.tabs.rollout.ro_mode, "warp drive")  # not a rollout mode: was a KeyError
        press_step = s.tabs.rollout.ro_step_btn
        send(client, s, press_step, True)
        assert s.tabs.rollout.ro_mode.value in s.tabs.rollout.modes(s.obs) and "warp drive" in " ".join(s.messages)
        send(client, s, s.tabs.observe.root_dd, "/etc")  # not an offered folder: never read
        assert s.tabs.observe.root_dd.value == str(assets["bench"]) and any("'/etc' is not one of" in m for m in s.messages)
        send(client, s, s.tabs.observe.t_slider, 10**9)
        assert s.obs.t == len(s.obs.traj) - 1 and s.tabs.observe.t_slider.value == s.obs.t
        assert s.errors == []


def test_hostile_files_give_messages_and_leave_the_view_consistent(assets):
    names = assets["names"]
    with served(assets, n_tabs=2) as (app, _clients, (s, other)):
        before = (s.tabs.observe.root_dd.value, tuple(s.tabs.observe.root_dd.options), s.obs.traj.name, s.obs.t)
        # A refused pickle in a folder opened by hand: the error shows, and every control goes back
        # to what the view shows (the dropdown used to stay on the new folder).
        s.tabs.observe.root_text.value = str(assets["allowed"] / "codec_root")
        s.tabs.observe.root_btn.value = False
        settle(s)
        assert "codec_0/traj_data.pkl" in s.messages[-1] and "_codecs.encode" in s.messages[-1], s.messages[-1]
        assert (s.tabs.observe.root_dd.value, tuple(s.tabs.observe.root_dd.options), s.obs.traj.name, s.obs.t) == before
        # Outside the allowed roots nothing is read.
        s.tabs.observe.root_text.value = "/etc"
        s.tabs.observe.root_btn.value = False
        settle(s)
        assert "outside the folders this server may open" in s.messages[-1] and s.tabs.observe.root_dd.value == before[0]
        # The hostile extra-data root: meta.json lists and absurd cameras show the trajectory with a note.
        s.tabs.observe.root_dd.value = str(assets["hostile"])
        settle(s)
        s.tabs.observe.traj_dd.value = names["metalist"]
        settle(s)
        assert s.obs.traj.name == names["metalist"] and s.obs.world is None  # no scene reference: a ground plane
        s.tabs.observe.traj_dd.value = names["bigcam"]
        settle(s)
        assert s.obs.traj.name == names["bigcam"] and s.obs.world is not None and any("camera unusable" in m for m in s.messages)
        assert s.plan is not None and s.plan.sim_frames.shape[-3:] == (32, 32, 3)  # rendered at the frames' size
        # A frame that is a named pipe: refused at once, the timestep stays where the view is.
        s.tabs.observe.traj_dd.value = names["pipe"]
        settle(s)
        t0 = time.perf_counter()
        s.tabs.observe.t_slider.value = 3
        settle(s)
        assert time.perf_counter() - t0 < 2.0 and any("not a regular file" in m for m in s.messages[-4:]) and s.obs.t != 3
        assert s.tabs.observe.t_slider.value == s.obs.t
        for _ in range(40):  # more timestep events on the pipe frame: the other tab is not held up
            s.tabs.observe.t_slider.value = 3 if s.tabs.observe.t_slider.value != 3 else 4
        t0 = time.perf_counter()
        other.tabs.observe.t_slider.value = min(other.obs.t + 1, other.tabs.observe.t_slider.max)
        settle(other)
        assert time.perf_counter() - t0 < 2.0
        assert s.errors == [] and other.errors == []


def test_checkpoint_warnings_reach_the_tab(assets, tmp_path):
    bad = tmp_path / "ckpt"
    shutil.copytree(assets["ckpt"], bad)
    (bad / "anchors.json").write_text("{not json")
    stats = json.loads((bad / "normalization.json").read_text())
    stats["latent_scaling_factor"] = 123.0
    (bad / "normalization.json").write_text(json.dumps(stats))
    with served(assets, checkpoint=bad) as (app, _, (s,)):
        w = app.resources.model_warnings
        assert any("anchors.json" in x for x in w) and any("latent_scaling_factor" in x for x in w)
        assert sum("anchors.json" in m or "latent_scaling_factor" in m for m in s.messages) == 2
    cfg = json.loads((bad / "config.json").read_text())
    del cfg["backbone"]
    (bad / "config.json").write_text(json.dumps(cfg))
    with served(assets, checkpoint=bad) as (app, _, (s,)):  # default backbone: the model no longer fits the weights
        assert "config.json has no 'backbone' section" in app.resources.model_error and "model unavailable" in s.status.content


# ---------------------------------------------------------------------------------------------- serving


def test_host_port_and_url_checks():
    assert url_for("::1", 8080) == "http://[::1]:8080" and url_for("0.0.0.0", 80) == "http://localhost:80"
    assert url_for("127.0.0.1", 8080) == "http://127.0.0.1:8080"
    with pytest.raises(ValueError, match="999.1.1.1"):
        resolve_host("999.1.1.1")
    with pytest.raises(ValueError, match="no network interface"):
        choose_port("203.0.113.7", free_port(), False)  # TEST-NET-3: an address this machine has not
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ValueError, match="in use.*--next-free-port"):
            choose_port("127.0.0.1", port, False)
        assert choose_port("127.0.0.1", port, True) > port


@pytest.mark.parametrize("argv, expect", [
    (["--host", "999.1.1.1"], "--host 999.1.1.1"),
    (["--host", "no-such-host.invalid"], "cannot be resolved"),
    (["--port", "abc"], "invalid int value"),
    (["--allow-root", "/no/such/dir"], "--allow-root /no/such/dir"),
])  # fmt: skip
def test_cli_errors_are_one_line(capsys, argv, expect):
    assert main([*argv, "--no-generate"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expect in err, err


def test_cli_port_in_use_is_an_error_and_debug_shows_the_traceback(assets, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        args = ["--port", str(port), "--data", str(assets["bench"]), "--checkpoint", str(assets["ckpt"])]
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"--port {port} on 127.0.0.1 is in use" in err
        assert main([*args, "--debug"]) == 2
        assert "Traceback" in capsys.readouterr().err


def test_ipv6_loopback_serves_at_a_bracketed_url(assets):
    from app.main import _bind_error

    # A capability of the host, not of the code: containers without an IPv6 loopback cannot bind ::1
    # at all (this machine and CI have one, so the test runs there).
    if not socket.has_ipv6 or _bind_error("::1", 0) is not None:
        pytest.skip("no IPv6 loopback on this machine")
    with served(assets, host="::1") as (app, _, (s,)):
        assert app.url.startswith("http://[::1]:") and s.obs is not None and app.token is None


def test_beyond_loopback_a_tab_sees_only_the_token_box_until_it_enters_the_token(assets):
    app = ExplorerApp(AppConfig(host="0.0.0.0", port=free_port(), checkpoint=assets["ckpt"], data=assets["bench"]))
    client = HeadlessClient(f"http://127.0.0.1:{app.port}")
    try:
        assert app.token is not None and len(app.token) >= 16
        t0 = time.time()
        while not app.gates and time.time() - t0 < 10:
            time.sleep(0.02)
        ((box, enter),) = app.gates.values()
        box.value = "wrong-token"
        enter.value = False
        time.sleep(0.3)
        assert not app.sessions and app.gates
        box.value = app.token
        enter.value = False
        (s,) = app.wait_for_sessions(1)
        settle(s)
        assert s.obs is not None and not app.gates
    finally:
        client.close()
        app.stop()
