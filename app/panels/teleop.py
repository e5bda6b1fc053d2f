"""The Teleop tab (issue 6 story 7): drive inside the model's imagination, next to what the real scene
shows at the same pose (`navwm.inference.TeleopSession`, on the tab's model worker).

A frame's networks run on the plan's torch threads (`--plan-threads`, the cores that are free:
app.scheduling.torch_threads) on the model worker's own thread, as a plan's do (issue 15: bench/app.py
teleop 21 -> 25 frames/s on 2 cores; a batch-1 frame gains less from them than a plan). Two threads
may round a reduction differently: checkpoints/navwm's bfloat16 frames are 51 dB PSNR from the
one-thread ones (median over 36 frames), nearer than bfloat16 is to float32 (47 dB).

When the next action will re-anchor the session (every `horizon` steps the newest imagined frames
become the context: the VAE and the backbone again, ~50 ms on one core), that is done right after
this frame is sent, in the same job: paced actions (a held key sends 8 a second) then find it done
instead of waiting for it every fourth frame, as they did when it ran on a thread of its own beside
the drawing (one action per 0.35 s with a training job beside the app: p90 of an action 100 ms
instead of 181); here it gets the plan's threads and the model worker's kept weight casts.
Back-to-back actions (bench/app.py) wait for it either way. The scene view is rendered after the
imagination: beside it, it slowed the model more than it saved (quiet 2-core machine).
"""

from __future__ import annotations

import time

import numpy as np
import viser

from app import views
from app.resources import intrinsics_of
from app.scheduling import torch_threads
from app.state import PATH_Z
from app.worker import Ticket
from navwm.geometry import to_world

# Teleop actions (dx, dy, dyaw) in spacing units / radians in the robot frame. Backward motion is
# outside the training data (GNM processing drops it), so "back" is small and labelled as such.
TELEOP_ACTIONS = {
    "forward": (1.0, 0.0, 0.0),
    "left": (0.6, 0.0, 0.35),
    "right": (0.6, 0.0, -0.35),
    "back": (-0.5, 0.0, 0.0),
    "stay": (0.0, 0.0, 0.0),
}
TELEOP_HOTKEYS = {"forward": "I", "left": "J", "back": "K", "right": "L", "stay": "space"}
RESET_HOTKEY = "R"
TELEOP_RGB = (0, 170, 255)
# How old a reading of the cores other processes use may be when a frame picks its torch threads
# (app.scheduling.free_threads): a held key's 8 actions a second read /proc about every fourth frame.
FREE_CORES_MAX_AGE_S = 0.5


class TeleopPanel:
    def __init__(self, s, tabs):
        self.s = s
        gui = s.client.gui
        cb = s._callback
        self.teleop = None  # navwm.inference.TeleopSession
        self.teleop_origin: np.ndarray | None = None  # world pose the teleop session started at
        self.teleop_frames: list[np.ndarray] = []
        self.teleop_steps = 0
        self.teleop_fps = 0.0
        self.teleop_threads = 1  # torch threads the last frame's networks ran on
        with tabs.add_tab("Teleop", viser.Icon.STEERING_WHEEL):
            gui.add_markdown("Drive inside the model's imagination. Hotkeys: **I** forward, **J** left, "
                             "**L** right, **K** back, **space** stay, **R** reset to reality (viser keeps "
                             "W/A/S/D/Q/E and the arrows for the camera).")  # fmt: skip
            self.tele_btns = {}
            for name in TELEOP_ACTIONS:
                self.tele_btns[name] = gui.add_button(f"{name} ({TELEOP_HOTKEYS[name]})")
                # on_hold fires once on press and then at 8 Hz while held: "hold to repeat".
                self.tele_btns[name].on_hold(cb("teleop", lambda n=name: self.request(n)), callback_hz=8.0)
            self.tele_reset = gui.add_button(f"Reset to reality ({RESET_HOTKEY})", icon=viser.Icon.REFRESH, color="red")
            self.tele_reset.on_click(cb("teleop-reset", lambda: self.request("reset")))
            self.tele_md = gui.add_markdown("_not driving_")
            self.tele_img = gui.add_image(views.blank_tile(text="press I"), label="imagined | real scene")
        # Hotkeys are viser commands (command palette); they work anywhere on the page.
        for name, key in TELEOP_HOTKEYS.items():
            cmd = gui.add_command(f"Teleop: {name}", hotkey=key, description=f"imagine one '{name}' step")
            cmd.on_trigger(cb("teleop", lambda n=name: self.request(n)))
            s.commands[name] = cmd
        cmd = gui.add_command("Teleop: reset to reality", hotkey=RESET_HOTKEY)
        cmd.on_trigger(cb("teleop-reset", lambda: self.request("reset")))
        s.commands["reset"] = cmd

    def apply_model(self, caps) -> None:
        wm = caps is not None and caps.world_model
        for btn in self.tele_btns.values():
            btn.disabled = not wm
        for name in (*TELEOP_HOTKEYS, "reset"):
            self.s.commands[name].disabled = not wm
        self.tele_md.content = "_not driving_" if caps is None or wm else "_teleop is off: this checkpoint has no world model to imagine frames with_"
        self.reset()

    def reset(self) -> None:
        self.s.worker.cancel("teleop")
        self.teleop = None
        self.teleop_frames = []
        self.teleop_steps = 0
        self.s.client.scene.remove_by_name("/teleop")

    def request(self, action: str) -> Ticket | None:
        s = self.s
        if action != "reset" and action not in TELEOP_ACTIONS:
            s.say(f"unknown teleop action {action!r}", "error")
            return None
        if action == "reset":
            with s.lock:
                self.reset()
                self.tele_md.content = "_back to reality: next action starts from the recorded frame_"
                if s.obs is not None:
                    self.tele_img.image = views.grid([[s.obs.obs, s.obs.obs]], ["reality"])
                    s.follow(s.obs.pose)
            return None
        if s.model.error is not None:
            s.say(f"cannot drive: {s.model.error}", "error")
            return None
        if not s.model.capabilities().world_model:
            s.say("cannot drive: teleop imagines every frame and this checkpoint has no world model (world_model.enabled = false)", "warn")
            return None
        return s.worker.submit("teleop", lambda ticket: self._job(ticket, action))

    def _job(self, ticket: Ticket, action: str) -> None:
        s = self.s
        p = s.model.predictor()
        plan = s.tabs.plan
        with s.lock:
            o = s.obs
            if o is None:
                return
            session = self.teleop
            steps, seed = s._int(plan.steps_slider, 1, 32), s._int(plan.seed_num, 0, 2**31 - 1)
        threads = plan.threads
        if session is None:
            # Encoded without the tab's lock: waiting in line for the model must not block the tab's GUI.
            with s.res.model_lock, torch_threads(threads, FREE_CORES_MAX_AGE_S):
                session = p.teleop(o.context, o.obs, spacing=o.spacing, steps=steps)
            with s.lock:
                if s.obs is not o:  # the observation changed meanwhile: this drive is stale
                    return
                self.teleop = session
                self.teleop_origin = o.pose.copy()
                self.teleop_frames = []
                self.teleop_t0 = time.perf_counter()
                self.teleop_steps = 0
        t0 = time.perf_counter()
        with s.res.model_lock, torch_threads(threads, FREE_CORES_MAX_AGE_S) as n:
            frame = session.imagine(TELEOP_ACTIONS[action], seed=seed + len(session.path))
        dt = time.perf_counter() - t0
        with s.lock:
            if session is not self.teleop:  # reset while imagining
                return
            self.teleop_threads = n
            local = session.pose  # (x, y, yaw) in spacing units in the start frame
            xy, yaw = to_world(local[None, :2] * o.spacing, np.array([local[2]]), self.teleop_origin[:2], float(self.teleop_origin[2]))
            pose = np.array([xy[0, 0], xy[0, 1], yaw[0]])
            real = o.world.renderer.render(pose, intrinsics_of(o.traj)).rgb[0] if o.world is not None else None
            self.teleop_frames.append(frame)
            self.teleop_steps += 1
            self.teleop_fps = self.teleop_steps / max(time.perf_counter() - self.teleop_t0, 1e-9)
            self.tele_img.image = views.grid([[frame, real if real is not None else views.blank_tile(text="no scene")]],
                                             [f"step {self.teleop_steps} ({action})"])  # fmt: skip
            path = np.asarray(session.path)  # (S, 3) start frame
            pxy, _ = to_world(path[:, :2] * o.spacing, path[:, 2], self.teleop_origin[:2], float(self.teleop_origin[2]))
            p3 = np.concatenate([pxy, np.full((len(pxy), 1), PATH_Z + 0.03)], 1)
            if len(p3) >= 2:
                s.client.scene.add_line_segments("/teleop/path", np.stack([p3[:-1], p3[1:]], 1), colors=TELEOP_RGB, thickness=0.06)
            s.frustum("/teleop/robot", o, pose, frame, TELEOP_RGB, 0.4)
            s.follow(pose)
            s.client.flush()
            self.tele_md.content = (f"step {self.teleop_steps}: {1e3 * dt:.0f} ms per imagined frame "
                                    f"({1.0 / max(dt, 1e-9):.1f} frames/s model on {n} torch thread{'s' if n != 1 else ''}, "
                                    f"{self.teleop_fps:.1f} frames/s served) · "
                                    f"pose x={pose[0]:.2f} y={pose[1]:.2f} yaw={np.rad2deg(pose[2]):.0f}°")  # fmt: skip
        if session.anchor_due:
            # The re-anchoring the next action would start with, now that this frame is out.
            with s.res.model_lock, torch_threads(threads, FREE_CORES_MAX_AGE_S):
                session.prepare()
