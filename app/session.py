"""One browser tab of the NavWM Explorer: its threads, its shared state and the frame around its panels
(issue 6; issue 16 item 5: one panel per tab).

    Session                 the tab: status line, notices, the camera (chase / bird's-eye / free), the
                            tab group and one panel per tab, each a module of app/panels/ that owns its
                            controls, their callbacks and its drawing:
                              observe.py   data folder, trajectory, timestep, goal; the scene, robot, goal
                              plan.py      planner controls, candidates in 3D + legend, candidate inspector,
                                           the large first-person view
                              rollout.py   recorded rollouts: timeline, policy <-> user control, export
                              teleop.py    driving inside the model's imagination
                              models.py    this tab's checkpoint, and two checkpoints compared side by side

Everything is per client (`client.gui`, `client.scene`), so two tabs never share a selection, a plan,
a rollout or a teleop session. GUI callbacks run nothing on viser's threads: each queues its handler
on the tab's `ui` worker (app/worker.py; file reads there, with timeouts, through app/safeio.py).
Model work (navwm.explore.decide, TeleopSession.imagine, navwm.eval.rollout) runs on the tab's
`model` worker, in FIFO order for the shared CPU (`Resources.model_lock`). A newer request of a lane
supersedes an older one; a superseded plan stops between two network calls (app/scheduling.py).
The app holds no model logic: it calls navwm's inference, planner and rollout code and draws what
comes back.

Controls are never trusted: handlers read them through `_pick` / `_int` / `_flag` (app/validate.py):
dropdown values outside their options are refused (the control goes back to its last good value),
numbers are clamped into range with a message in the tab. A selection that fails to load puts every
selection control back to what the view shows (`_selecting`).

Controls the server sets itself (`_set`) fire no handlers: viser calls update callbacks on the thread
that assigns, so `_set` marks only that thread (thread-local), and `_later` drops events raised on a
marked thread at the moment they are raised. A user's event arriving on viser's thread while a worker
updates controls is never dropped (no flag is read later, on another thread).
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass

import numpy as np
import viser

from app import views
from app.resources import ModelUnavailable
from app.scheduling import Cancelled
from app.state import Goal, Observation, PlanView
from app.validate import Refused, choice, clamp_int, flag
from app.worker import LatestWorker, Ticket
from navwm.data.gnm import GNMFormatError
from navwm.inference import forget_casts, kept_casts

CAMERA_MODES = ("chase", "bird's-eye", "free")
REAIM_DELAYS_S = (1.5, 4.0, 8.0)  # re-aim the first view after these delays if the page moved its camera
# Chase camera: behind and above the robot, looking a little ahead (metres), as driving viewers do.
CHASE_BACK_M, CHASE_UP_M, CHASE_AHEAD_M = 2.6, 3.4, 2.0  # steep enough to see over shelves and desks
BIRD_UP_M = 14.0


class TabWorkers:
    """The two threads of a tab: `ui` runs GUI handlers (file reads, drawing), `model` runs plans,
    teleop and rollouts. `submit` / `is_current` / `cancel` are the model worker's; `wait_idle` and
    `busy` cover both (a handler may submit model work), so tests and benches wait on one object.

    The model worker keeps the bfloat16 weight copies of its networks from call to call
    (`navwm.inference.kept_casts`, issue 15: a teleop frame at batch 1 cast all the CDiT's weights
    again: ~4 ms of ~37 a frame on one core); `forget_casts` drops them when the tab switches checkpoint."""

    def __init__(self, name: str, on_error):
        self.ui = LatestWorker(f"{name}-ui", on_error=on_error)
        self.model = LatestWorker(f"{name}-model", on_error=on_error, around=kept_casts)

    def submit(self, lane: str, fn) -> Ticket:
        return self.model.submit(lane, fn)

    def is_current(self, ticket: Ticket) -> bool:
        return self.model.is_current(ticket)

    def cancel(self, lane: str) -> None:
        self.model.cancel(lane)

    def forget_casts(self) -> None:
        """Drop the model worker's weight copies (on its thread, after what is queued there now)."""
        self.model.submit("forget-casts", lambda _ticket: forget_casts())

    @property
    def dropped(self) -> int:
        return self.model.dropped

    @property
    def busy(self) -> bool:
        return self.ui.busy or self.model.busy

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until both threads are idle at once; False on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not (self.ui.wait_idle(left) and self.model.wait_idle(max(deadline - time.monotonic(), 0.0))):
                return False
            if not self.busy:
                return True

    def close(self) -> None:
        self.ui.close()
        self.model.close()


@dataclass
class Panels:
    observe: object
    plan: object
    rollout: object
    teleop: object
    models: object


class Session:
    """State, GUI and scene of one client. `host` is the server side the tab needs (duck-typed, so this
    module imports nothing of app.main): `.config`, `.resources`, `.allowed_folder(path)`,
    `.allowed_checkpoint(path)`, `.set_initial_camera(look_at, position)`."""

    def __init__(self, host, client: viser.ClientHandle):
        from app.panels import models, observe, plan, rollout, teleop

        self.app = host
        self.res = host.resources
        self.client = client
        self.model = self.res.model()  # this tab's checkpoint (app.resources.ModelEntry); the Models tab switches it
        self.lock = threading.RLock()
        self.worker = TabWorkers(f"client{client.client_id}", on_error=self._job_failed)
        self._tls = threading.local()  # .suspend: this thread is updating controls itself (no callbacks)
        self.errors: list[str] = []  # tracebacks of unexpected exceptions in this tab (tests assert none)
        self.events = 0  # GUI events queued for the ui thread (tests wait on it)
        self._good: dict[int, object] = {}  # last accepted value per control (id of the handle)
        self._selection: list[tuple] | None = None  # the selection controls as the current view shows them
        self.obs: Observation | None = None
        self.goal: Goal | None = None
        self.plan: PlanView | None = None
        self.messages: list[str] = []  # everything shown in the status line, newest last (tests read it)
        self.commands: dict[str, object] = {}
        self._camera_set = False
        self._aim: np.ndarray | None = None
        self.follow_pose: np.ndarray | None = None  # the pose the chase camera follows
        self.closed = False
        gui = client.gui
        self.status = gui.add_markdown("**NavWM Explorer** — starting…")
        # Why features are off: the selected data (no scene / labels) and the checkpoint (a baseline).
        self.data_notice = gui.add_markdown("", visible=False)
        self.model_notice = gui.add_markdown("", visible=False)
        self.camera_dd = gui.add_button_group("Camera", CAMERA_MODES)
        self.camera_dd.on_click(lambda e: self._later("camera", lambda v=e.target.value: self._on_camera(v)))
        self.camera_mode = "chase"
        group = gui.add_tab_group()
        self.tabs = Panels(observe=observe.ObservePanel(self, group), plan=plan.PlanPanel(self, group),
                           rollout=rollout.RolloutPanel(self, group), teleop=teleop.TeleopPanel(self, group),
                           models=models.ModelsPanel(self, group))  # fmt: skip
        self.client.camera.on_update(lambda _: self._aim_camera() if self._aim is not None else None)
        self.apply_model()

    # ================================================================== messages
    def say(self, text: str, level: str = "info") -> None:
        """Show `text` in the status line (and as a notification for warnings / errors)."""
        self.messages.append(text)
        icon = {"info": "", "warn": "⚠️ ", "error": "❌ "}[level]
        model = self.model.error
        head = "**NavWM Explorer**" + (f" — ❌ model unavailable: {model}" if model else "")
        self.status.content = f"{head}\n\n{icon}{text}"
        if level != "info":
            self.client.add_notification("NavWM Explorer", text, color="red" if level == "error" else "yellow",
                                         auto_close_seconds=6.0)  # fmt: skip

    def _callback(self, lane: str, fn):
        """A viser callback that queues `fn` on the tab's ui thread (`_later`)."""
        return lambda _event: self._later(lane, fn)

    def _later(self, lane: str, fn) -> None:
        """Run `fn` through `_guard` on the ui thread; a newer call of the same lane replaces a
        pending one. Nothing runs on the caller's (viser's) thread, so a slow file can hold no
        callback thread. Whether the event is the server's own (`_set` on this very thread) is
        decided here, when it is raised."""
        if getattr(self._tls, "suspend", False) or self.closed:
            return
        self.events += 1
        try:
            self.worker.ui.submit(lane, lambda _ticket: self._guard(fn))
        except RuntimeError:  # the tab closed meanwhile
            pass

    def _guard(self, fn) -> None:
        """Run a GUI handler under the tab's lock so that bad input shows a message in the tab instead
        of raising into viser: refused / clamped values warn, bad data and missing models are errors,
        anything else is a bug, recorded in `errors` with its traceback."""
        try:
            with self.lock:
                fn()
        except Refused as e:
            self.say(str(e), "warn")
        except (GNMFormatError, ValueError, ModelUnavailable, OSError) as e:
            self.say(str(e), "error")
        except Exception as e:
            self._unexpected(e, traceback.format_exc())

    def _unexpected(self, e: BaseException, tb: str) -> None:
        self.errors.append(tb)
        print(tb, flush=True)
        try:
            self.say(f"internal error: {type(e).__name__}: {e}", "error")
        except Exception:  # the tab may be gone
            pass

    def _job_failed(self, lane: str, e: BaseException, tb: str) -> None:
        if isinstance(e, Cancelled):  # superseded by the tab's newer request: nothing to report
            return
        if not isinstance(e, (GNMFormatError, ValueError, ModelUnavailable, OSError)):
            self.errors.append(tb)
            print(tb, flush=True)
        self.say(f"{lane} failed: {type(e).__name__}: {e}", "error")

    def _set(self, handle, **props) -> None:
        """Update controls without firing their callbacks (on this thread; other threads' events still run)."""
        self._tls.suspend = True
        try:
            for k, v in props.items():
                # viser casts an assignment to the type of the value a control holds; one holding a
                # value of another type (never sent by a page, see _restore) is reset first.
                if k == "options" and not isinstance(handle._impl.value, str):
                    handle._impl.value = str(v[0])
                elif k == "value" and type(handle._impl.value) is not type(v) and not isinstance(v, type(handle._impl.value)):
                    handle._impl.value = v
                setattr(handle, k, v)
        finally:
            self._tls.suspend = False

    # ================================================================== reading controls (never trusted)
    def _pick(self, handle, options=None) -> str:
        """A dropdown's value, refused when it is not among `options` (default: the handle's own);
        the control then goes back to its last good value."""
        opts = tuple(handle.options if options is None else options)
        try:
            v = choice(handle.value, opts, handle.label)
        except Refused:
            good = self._good.get(id(handle))
            self._restore(handle, good if good in opts else opts[0])
            raise
        self._good[id(handle)] = v
        return v

    def _int(self, handle, lo: int, hi: int, fix: bool = True) -> int:
        """A slider / number as an integer in [lo, hi]: clamped with a warning in the tab (and the
        control moved there when `fix`); a non-number is refused and the control reset."""
        try:
            v, note = clamp_int(handle.value, lo, hi, handle.label)
        except Refused:
            good = self._good.get(id(handle))
            self._restore(handle, good if isinstance(good, int) and lo <= good <= hi else lo)
            raise
        if note and fix:
            self._set(handle, value=v)
            self.say(note, "warn")
        self._good[id(handle)] = v
        return v

    def _flag(self, handle) -> bool:
        try:
            return flag(handle.value, handle.label)
        except Refused:
            self._restore(handle, bool(self._good.get(id(handle), False)))
            raise

    def _restore(self, handle, value) -> None:
        """Put a control back to `value` (`_set` replaces a value of another type first: only ever
        set in-process, e.g. by the fuzz test, as viser casts what a page sends)."""
        self._set(handle, value=value)

    def _remember_selection(self) -> None:
        """The selection controls as the view now shows them (restored when a new selection fails)."""
        out = []
        for h in self.tabs.observe.selection_handles():
            opts = tuple(h.options) if hasattr(h, "options") else None
            v = h.value
            ok = v in opts if opts is not None else isinstance(v, int) and not isinstance(v, bool)
            if ok:  # a control still holding an unchecked value of another handler is left out
                out.append((h, opts, getattr(h, "max", None), v))
        self._selection = out

    def _selecting(self, fn):
        """`fn` as a selection change: when it fails (a folder whose pickle is refused, a missing
        frame), every selection control returns to what the view still shows, then the error is
        reported as usual."""

        def run() -> None:
            try:
                fn()
            except BaseException:
                if self._selection is not None:
                    for h, opts, mx, value in self._selection:
                        props = {}
                        if opts is not None:
                            props["options"] = opts
                        if mx is not None:
                            props["max"] = mx
                        self._set(h, **props, value=value)
                raise
            self._remember_selection()

        return run

    # ================================================================== life cycle
    def start(self) -> None:
        """Initial selection (a seen family's test scene of the first data folder), on the ui thread."""
        self.tabs.observe.start()
        self._later("ready", self._greet)

    def _greet(self) -> None:
        m = self.model
        for w in m.warnings:
            self.say(f"checkpoint `{m.checkpoint}`: {w}", "warn")
        if m.error:
            self.say("Browse the data; predictions need a checkpoint.", "warn")
        else:
            c, caps = m.predictor().cfg, m.capabilities()
            head = f"{caps.head} head: K={c.trajectory.num_anchors} candidates" if caps.proposals else "no trajectory head"
            self.say(f"ready · checkpoint `{m.checkpoint}` ({c.name}, {head}, N={c.frames.horizon} steps, "
                     f"{c.frames.image_size} px, {m.precision})" + (" · baseline: the notice below says what is off" if caps.missing() else ""))  # fmt: skip

    def apply_model(self) -> None:
        """Switch the panels to this tab's checkpoint (`self.model`): what a baseline lacks goes off,
        with a notice saying why; the K controls are sized from the checkpoint."""
        caps = self.model.capabilities()
        lines = caps.missing() if caps is not None else []
        self.model_notice.content = (f"**This is a baseline / ablation checkpoint** (`{self.model.checkpoint}`), so some features are off:\n\n"
                                     + "\n".join(f"- {ln}" for ln in lines)) if lines else ""  # fmt: skip
        self.model_notice.visible = bool(lines)
        for panel in (self.tabs.plan, self.tabs.rollout, self.tabs.teleop):
            panel.apply_model(caps)

    def num_candidates(self) -> int:
        """K of this tab's checkpoint (8 without a usable one)."""
        try:
            return max(1, int(self.model.predictor().cfg.trajectory.num_anchors))
        except ModelUnavailable:
            return 8

    def context_len(self) -> int:
        try:
            return self.model.predictor().cfg.frames.context
        except ModelUnavailable:
            return 4

    def observation_changed(self) -> None:
        """A new observation: drives and rollouts from the old one end, the goal is re-read (and re-planned)."""
        self.tabs.teleop.reset()
        self.tabs.rollout.reset()
        self.follow(self.obs.pose, first=not self._camera_set)
        self.tabs.observe.on_goal()

    def close(self) -> None:
        self.closed = True
        self.tabs.rollout.playing = False
        self.worker.close()  # a running plan sees its ticket superseded and stops at its next network call

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until the tab's ui and model threads are both idle (tests, bench)."""
        return self.worker.wait_idle(timeout)

    # ================================================================== 3D helpers shared by the panels
    def camera_height(self, o: Observation) -> float:
        """Metres above the floor of the robot camera: the scene's, else the checkpoint's training value."""
        if o.world is not None:
            return float(o.world.scene.camera_height)
        try:
            return float(self.model.predictor().cfg.frames.camera_height)
        except ModelUnavailable:
            return 0.5

    def frustum(self, name: str, o: Observation, pose: np.ndarray, image: np.ndarray, color, scale: float = 0.35, scene=None) -> None:
        from app.resources import intrinsics_of

        k = intrinsics_of(o.traj)
        (scene or self.client.scene).add_camera_frustum(
            name, fov=np.deg2rad(k.vfov_deg), aspect=k.width / k.height, scale=scale, image=np.ascontiguousarray(image), color=color,
            wxyz=views.camera_wxyz(pose[2]), position=(pose[0], pose[1], self.camera_height(o)))  # fmt: skip

    # ================================================================== camera
    def _on_camera(self, mode) -> None:
        self.camera_mode = choice(mode, CAMERA_MODES, "Camera")
        if self.follow_pose is not None and self.camera_mode != "free":
            self._aim = self.follow_pose.copy()
            self._aim_camera()

    def follow(self, pose: np.ndarray, first: bool = False) -> None:
        """Keep the robot at `pose` (world x, y, yaw) in view: the chase camera moves behind it, the
        bird's-eye camera above it; "free" leaves the camera to the user."""
        self.follow_pose = np.asarray(pose, np.float64).copy()
        if self.camera_mode == "free" and self._camera_set:
            return
        self._aim = self.follow_pose.copy()
        self._aim_camera()
        if first:
            # A freshly loaded page applies its own initial camera after the first messages, later the
            # busier the machine; aim again after a while, as long as the page's camera is not where
            # this view put it (nudged by 1 mm: viser skips a camera update equal to its last one).
            p = self.follow_pose.copy()
            for delay in REAIM_DELAYS_S:
                timer = threading.Timer(delay, lambda: self._reaim(p))
                timer.daemon = True
                timer.start()

    def _reaim(self, pose: np.ndarray) -> None:
        with self.lock:
            if self.closed or self._aim is not None or self.follow_pose is None or not np.allclose(self.follow_pose, pose):
                return  # the tab closed, an aim is still pending, or another view is up by now
            target = self.camera_target(pose)[1]
            try:
                if np.linalg.norm(np.asarray(self.client.camera.position) - target) < 0.5:
                    return  # the page kept this view's camera
                self._aim = pose + np.array([1e-3, 0.0, 0.0])
                self._aim_camera()
            except Exception:  # the tab may have closed meanwhile
                pass

    def camera_target(self, pose: np.ndarray, mode: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(look_at, position) of the camera for the robot at `pose` in `mode` (default: the tab's)."""
        x, y, yaw = (float(v) for v in pose)
        c, s = np.cos(yaw), np.sin(yaw)
        if (mode or self.camera_mode) == "bird's-eye":
            # Straight down would make "up" ambiguous: a little behind, so the robot's forward points up the screen.
            return np.array([x + c * 1.5, y + s * 1.5, 0.0]), np.array([x - c * 0.6, y - s * 0.6, BIRD_UP_M])
        look_at = np.array([x + c * CHASE_AHEAD_M, y + s * CHASE_AHEAD_M, 0.3])
        return look_at, np.array([x - CHASE_BACK_M * c, y - CHASE_BACK_M * s, CHASE_UP_M])

    def _aim_camera(self) -> None:
        """Point the page's camera at the robot. The browser reports its camera only after it has
        connected, and viser's camera handle needs that first report, so an early aim waits for it.
        The first view of the app also becomes the server's initial camera (new pages, "Reset view")."""
        cam = self.client.camera
        if self._aim is None:
            return
        look_at, position = self.camera_target(self._aim, "chase" if self.camera_mode == "free" else None)
        self.app.set_initial_camera(look_at, position)
        if cam.update_timestamp == 0.0:
            return
        self._aim = None
        with self.client.atomic():
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(position)  # viser moves look_at along with the position: set it after
            cam.look_at = tuple(look_at)
        self._camera_set = True
