"""One browser tab of the NavWM Explorer: its GUI, its 3D scene and its state (issue 6, user stories 1-9).

Everything here is per client (`client.gui`, `client.scene`), so two tabs never share a selection,
a plan, a rollout or a teleop session. GUI callbacks run nothing on viser's threads: each one submits
its handler to the tab's `ui` worker (app/worker.py; file reads happen there, with timeouts, through
app/safeio.py), and model calls (`Predictor.predict`, `TeleopSession.imagine`), the planner and the
rollout (`app/backends.py` -> `navwm.eval`) run on the tab's `model` worker, queued FIFO for the shared
model (`Resources.model_lock`). A newer request of a lane supersedes an older one; a superseded plan
stops between two network calls (app/scheduling.py). The app holds no model logic: it calls the same
inference, planner and rollout code that evaluation uses and draws what comes back.

Controls are never trusted: a websocket can send any value. Handlers read them through
`_pick` / `_int` / `_flag` (app/validate.py): dropdown values outside their options are refused (the
control goes back to its last good value), numbers are clamped into range with a message in the
tab. A selection that fails to load (a broken pickle in a new folder) puts every selection control
back to what the view shows.

Frames: world z-up metres (the benchmark scene's frame, or the trajectory's odometry frame for
upstream GNM folders); model waypoints are in spacing units in the current robot frame and go to
the world with `navwm.geometry.to_world`. Letters: K candidates, N horizon, M context frames.

What is on depends on the selected trajectory and the checkpoint (`_apply_availability`):
  - real robot data (no scene reference in meta.json, e.g. RECON / SCAND processed upstream): a
    ground plane at z = 0 under the recorded path instead of the scene mesh; closed-loop rollouts and
    floor-click goals are not offered (both render new views from the scene), and the real depth /
    semantics rows appear only when the folder has labels (navwm-label). A notice at the top says so.
    Mixed roots switch per trajectory.
  - baseline checkpoints (`app.resources.Capabilities`): without a world model the planner ranks the
    head's own proposals by intent (no imagination), and CEM, imagined rollouts and teleop are off;
    heads without an anchor codebook draw no anchors; a notice says what is missing and why.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import viser

from app import views
from app import backends
from app.backends import FeatureUnavailable
from app.resources import ModelUnavailable, World, camera_and_note, intrinsics_of, scene_ref
from app.scheduling import Cancelled, cancellable
from app import safeio
from app.validate import Refused, choice, clamp_int, flag, text, vector3
from app.worker import LatestWorker, Ticket
from navwm.constants import CLASS_ID, SEMANTIC_CLASSES
from navwm.data.gnm import GNMFormatError, Trajectory
from navwm.eval.metrics import ate
from navwm.geometry import future_waypoints, to_world

if TYPE_CHECKING:
    from app.main import ExplorerApp

GOAL_MODES = ("later frame", "dataset frame", "floor click", "no goal")
SPLITS = ("test", "train", "all")
WALKABLE = {CLASS_ID[c] for c in ("floor", "road", "sidewalk", "terrain")}
PATH_Z = 0.06  # curves float a little above the floor so they are not z-fighting with it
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
REAIM_DELAYS_S = (1.5, 4.0, 8.0)  # re-aim the first view after these delays if the page moved its camera
GROUND_RGB = (150, 140, 122)  # the ground plane drawn under real robot data (no scene mesh)
ROLLOUT_MODES = {"imagined (paper)": "imagined", "closed loop (simulator)": "closed_loop", "dataset replay": "replay"}
# Ranges the server enforces whatever the page sends (the sliders show the same ones).
GOAL_OFFSET = (1, 60)
TOP_K = (1, 8)
FLOW_STEPS = (1, 32)
SEED = (0, 2**31 - 1)
EXECUTE = (1, 8)


class TabWorkers:
    """The two threads of a tab: `ui` runs GUI handlers (file reads, drawing), `model` runs plans,
    teleop and rollouts. `submit` / `is_current` / `cancel` are the model worker's; `wait_idle` and
    `busy` cover both (a handler may submit model work), so tests and benches wait on one object."""

    def __init__(self, name: str, on_error):
        self.ui = LatestWorker(f"{name}-ui", on_error=on_error)
        self.model = LatestWorker(f"{name}-model", on_error=on_error)

    def submit(self, lane: str, fn) -> Ticket:
        return self.model.submit(lane, fn)

    def is_current(self, ticket: Ticket) -> bool:
        return self.model.is_current(ticket)

    def cancel(self, lane: str) -> None:
        self.model.cancel(lane)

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
class Observation:
    """What the model sees at timestep t of a trajectory (M context frames + current frame)."""

    traj: Trajectory
    t: int
    context: np.ndarray  # (M, H, W, 3) uint8 frames t-M..t-1 (the first frame repeats near the start)
    obs: np.ndarray  # (H, W, 3)
    spacing: float  # metres per waypoint unit of this dataset
    pose: np.ndarray  # (3,) world (x, y, yaw)
    world: World | None  # the benchmark scene, None for upstream GNM data
    note: str = ""  # e.g. "no data_config spacing: using the model's"


@dataclass
class Goal:
    image: np.ndarray | None  # (H, W, 3) or None (no goal)
    pose: np.ndarray | None  # (3,) world pose when known
    label: str
    index: int | None = None  # frame index when the goal is a frame of the observation's trajectory


@dataclass
class PlanView:
    """The last plan of this tab: candidates, the planner's verdict and what was imagined / predicted.

    C candidates: the K proposals of the model (foresight / sample / intent policies and goal-free
    predictions) or the CEM planner's last population. F imagined frames per candidate (N, or 1 for
    the CEM end frames).
    """

    obs: Observation
    goal: Goal
    planner: str  # "foresight" | "cem" | "sample" | "intent" | "none" (goal-free / planner unavailable)
    candidates: np.ndarray  # (C, N, 3) spacing units, robot frame at t
    probs: np.ndarray | None  # (C,) intent probabilities (None for CEM samples)
    anchors: np.ndarray | None  # (K, 2) the anchor codebook, spacing units; None for heads without one
    world_xy: np.ndarray  # (C, N, 2) candidate positions in the world
    world_yaw: np.ndarray  # (C, N)
    frames: np.ndarray | None = None  # (C, F, H, W, 3) imagined frames
    depth: np.ndarray | None = None  # (C, N, r, r) predicted depth (proposals only)
    semantic: np.ndarray | None = None  # (C, N, r, r) predicted class ids (proposals only)
    chosen: int | None = None
    scores: np.ndarray | None = None  # (C,) higher is better; -inf = did not compete
    scorer: str = ""
    explanation: str = ""
    sim_frames: np.ndarray | None = None  # (C, N, H, W, 3) what the scene shows at each candidate pose
    # The world model's geometric prior: the current frame warped by the predicted depth to each pose
    # (issue 13), and where it was visible; the imagined frames add what the warp could not know.
    prior_frames: np.ndarray | None = None  # (C, N, H, W, 3)
    prior_visible: np.ndarray | None = None  # (C, N, H, W) bool
    timings: dict = field(default_factory=dict)

    @property
    def rank_key(self) -> np.ndarray:
        """(C,) what orders candidates for display: planner scores, else intent probabilities."""
        if self.planner == "cem" and self.scores is not None:
            return np.where(np.isfinite(self.scores), self.scores, -1e30)
        return self.probs if self.probs is not None else np.zeros(len(self.candidates))


class Session:
    """State, GUI and scene of one client; built in `ExplorerApp.on_connect`."""

    def __init__(self, app: "ExplorerApp", client: viser.ClientHandle):
        self.app = app
        self.res = app.resources
        self.client = client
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
        self.floor_goal: np.ndarray | None = None  # (3,) world pose picked by a click
        self.teleop = None  # navwm.inference.TeleopSession
        self.teleop_origin: np.ndarray | None = None  # world pose the teleop session started at
        self.teleop_frames: list[np.ndarray] = []
        self.teleop_steps = 0
        self.teleop_fps = 0.0
        self.rollout = None  # backend rollout object
        self.rollout_log: list[dict] = []
        self.playing = False
        self.messages: list[str] = []  # everything shown in the status line, newest last (tests read it)
        self.plan_count = 0
        self.last_plan_ms: dict[str, float] = {}
        self._scene_key: tuple | None = None
        self._noted: set[str] = set()  # data notes already shown (e.g. a spacing fallback)
        self._camera_set = False
        self._aim: np.ndarray | None = None
        self.closed = False
        self._build_gui()
        self._register_scene_events()

    # ================================================================== GUI
    def _build_gui(self) -> None:
        gui = self.client.gui
        self.status = gui.add_markdown("**NavWM Explorer** — starting…")
        # Why features are off: the selected data (no scene / labels) and the checkpoint (a baseline).
        self.data_notice = gui.add_markdown("", visible=False)
        self.model_notice = gui.add_markdown("", visible=False)
        caps = self.res.capabilities()
        tabs = gui.add_tab_group()
        with tabs.add_tab("Observe", viser.Icon.EYE):
            with gui.add_folder("Observation"):
                roots = [str(p) for p in self.app.config.data_roots]
                self.root_dd = gui.add_dropdown("Data folder", roots, initial_value=roots[0])
                self.root_text = gui.add_text("Open GNM folder", "", hint="path of any GNM / visualnav-transformer root")
                self.root_btn = gui.add_button("Open folder", icon=viser.Icon.FOLDER_OPEN)
                self.dataset_dd = gui.add_dropdown("Dataset", ("-",))
                self.split_dd = gui.add_dropdown("Split", SPLITS, initial_value="test")
                self.traj_dd = gui.add_dropdown("Trajectory", ("-",))
                self.t_slider = gui.add_slider("Timestep", 0, 1, 1, 0)
                self.obs_img = gui.add_image(views.blank_tile(text="no data"), label="context … current")
            with gui.add_folder("Goal"):
                self.goal_dd = gui.add_dropdown("Goal", GOAL_MODES, initial_value="later frame")
                self.goal_offset = gui.add_slider("Goal offset (frames)", *GOAL_OFFSET, 1, 12)
                self.goal_traj_dd = gui.add_dropdown("Goal trajectory", ("-",), visible=False)
                self.goal_frame = gui.add_slider("Goal frame", 0, 1, 1, 0, visible=False)
                self.goal_hint = gui.add_markdown("", visible=False)
                self.goal_img = gui.add_image(views.blank_tile(text="no goal"), label="goal")
        with tabs.add_tab("Plan", viser.Icon.ROUTE):
            with gui.add_folder("Foresight planner"):
                try:
                    policies, scorers, default = planner_options(backends.planner(), caps)
                except FeatureUnavailable as e:
                    policies, scorers, default = ("unavailable",), ("unavailable",), "unavailable"
                    gui.add_markdown(f"**planner unavailable**: {e}")
                self.policy_dd = gui.add_dropdown("Planner", policies, initial_value=policies[0])
                self.scorer_dd = gui.add_dropdown("Scorer", scorers, initial_value=default)
                self.k_slider = gui.add_slider("Candidates (top-K)", *TOP_K, 1, TOP_K[1])
                # Start from the checkpoint's own Euler step count (what evaluation uses).
                try:
                    default_steps = int(self.res.predictor().cfg.world_model.sample_steps)
                except Exception:  # no usable model: the page already says why
                    default_steps = 8
                self.steps_slider = gui.add_slider("Flow steps", *FLOW_STEPS, 1, min(max(default_steps, FLOW_STEPS[0]), FLOW_STEPS[1]))
                self.seed_num = gui.add_number("Sampling seed", 0, min=SEED[0], max=SEED[1], step=1)
                self.frustums_cb = gui.add_checkbox("Imagined frames in 3D", True)
                self.auto_cb = gui.add_checkbox("Re-plan on change", True)
                self.plan_btn = gui.add_button("Plan", icon=viser.Icon.PLAYER_PLAY, color="green")
                self.latency_md = gui.add_markdown("_no plan yet_")
                self.chart = gui.add_plotly(views.score_figure(None, np.zeros(1), None, ""), aspect=1.6)
                self.why_md = gui.add_markdown("")
                self.foresight_img = gui.add_image(views.blank_tile(text="plan first"), label="imagined t+1..t+N of every candidate")
            with gui.add_folder("Candidate"):
                self.cand_slider = gui.add_slider("Candidate", 0, 7, 1, 0)
                self.cand_md = gui.add_markdown("")
                self.cand_img = gui.add_image(views.blank_tile(text="plan first"), label="imagined / predicted vs real")
                self.legend = gui.add_html(views.semantic_legend_html())
        with tabs.add_tab("Rollout", viser.Icon.PLAYER_TRACK_NEXT):
            self.ro_mode = gui.add_dropdown("Mode", tuple(ROLLOUT_MODES), initial_value="imagined (paper)")
            self.ro_execute = gui.add_slider("Waypoints per decision", *EXECUTE, 1, 1)
            self.ro_step_btn = gui.add_button("Step", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.ro_play_btn = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.ro_pause_btn = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.ro_reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.ro_md = gui.add_markdown("_no rollout_")
            self.ro_img = gui.add_image(views.blank_tile(text="no rollout"), label="rollout observation")
            with gui.add_folder("Export"):
                self.export_gif = gui.add_button("Export GIF + JSON", icon=viser.Icon.DOWNLOAD)
                self.export_mp4 = gui.add_button("Export MP4 + JSON", icon=viser.Icon.DOWNLOAD)
        with tabs.add_tab("Teleop", viser.Icon.STEERING_WHEEL):
            gui.add_markdown("Drive inside the model's imagination. Hotkeys: **I** forward, **J** left, "
                             "**L** right, **K** back, **space** stay, **R** reset to reality (viser keeps "
                             "W/A/S/D/Q/E and the arrows for the camera).")  # fmt: skip
            self.tele_btns = {}
            for name in ("forward", "left", "right", "back", "stay"):
                self.tele_btns[name] = gui.add_button(f"{name} ({TELEOP_HOTKEYS[name]})")
            self.tele_reset = gui.add_button(f"Reset to reality ({RESET_HOTKEY})", icon=viser.Icon.REFRESH, color="red")
            self.tele_md = gui.add_markdown("_not driving_" if caps is None or caps.world_model else
                                            "_teleop is off: this checkpoint has no world model to imagine frames with_")
            self.tele_img = gui.add_image(views.blank_tile(text="press I"), label="imagined | real scene")

        # --- callbacks: each one only queues its handler on the tab's ui thread (`_later`). One lane
        # per handler: a newer event replaces a pending one of the same handler only (which reads
        # the controls when it runs), never another handler's.
        cb = self._callback
        self.root_dd.on_update(cb("root", self._selecting(self._on_root)))
        self.root_btn.on_click(cb("open", self._selecting(self._on_open_folder)))
        self.dataset_dd.on_update(cb("dataset", self._selecting(self._on_dataset)))
        self.split_dd.on_update(cb("split", self._selecting(self._on_dataset)))
        self.traj_dd.on_update(cb("traj", self._selecting(self._on_traj)))
        self.t_slider.on_update(cb("timestep", self._selecting(self._on_timestep)))
        for h in (self.goal_dd, self.goal_offset, self.goal_frame):
            h.on_update(cb("goal", self._on_goal))
        self.goal_traj_dd.on_update(cb("goal-traj", lambda: (self._on_goal_traj(), self._on_goal())))
        self.plan_btn.on_click(lambda _: self._plan_clicked())
        self.frustums_cb.on_update(cb("redraw", self._redraw_plan))
        for h in (self.k_slider, self.steps_slider, self.seed_num, self.policy_dd, self.scorer_dd):
            h.on_update(cb("replan", self._maybe_replan))
        self.auto_cb.on_update(cb("auto", lambda: self._flag(self.auto_cb)))
        self.cand_slider.on_update(cb("candidate", self._on_candidate))
        self.ro_mode.on_update(cb("rollout-reset", lambda: self.request_rollout("reset")))
        self.ro_step_btn.on_click(cb("rollout-step", lambda: self.request_rollout("step")))
        self.ro_play_btn.on_click(cb("rollout-step", lambda: self.request_rollout("play")))
        self.ro_pause_btn.on_click(lambda _: self.request_rollout("pause"))  # only clears a flag: at once
        self.ro_reset_btn.on_click(cb("rollout-reset", lambda: self.request_rollout("reset")))
        self.export_gif.on_click(cb("export", lambda: self.export("gif")))
        self.export_mp4.on_click(cb("export", lambda: self.export("mp4")))
        for name, btn in self.tele_btns.items():
            # on_hold fires once on press and then at 8 Hz while held: "hold to repeat".
            btn.on_hold(cb("teleop", lambda n=name: self.request_teleop(n)), callback_hz=8.0)
        self.tele_reset.on_click(cb("teleop-reset", lambda: self.request_teleop("reset")))
        # Hotkeys are viser commands (command palette); they work anywhere on the page.
        self.commands = {}
        for name, key in TELEOP_HOTKEYS.items():
            cmd = gui.add_command(f"Teleop: {name}", hotkey=key, description=f"imagine one '{name}' step")
            cmd.on_trigger(cb("teleop", lambda n=name: self.request_teleop(n)))
            self.commands[name] = cmd
        cmd = gui.add_command("Teleop: reset to reality", hotkey=RESET_HOTKEY)
        cmd.on_trigger(cb("teleop-reset", lambda: self.request_teleop("reset")))
        self.commands["reset"] = cmd
        plan_cmd = gui.add_command("Plan", hotkey="P", description="re-plan from the current observation")
        plan_cmd.on_trigger(lambda _: self._plan_clicked())
        self.commands["plan"] = plan_cmd
        self._apply_model_caps(caps, policies)

    def _register_scene_events(self) -> None:
        self.client.camera.on_update(lambda _: self._aim_camera() if self._aim is not None else None)

        @self.client.scene.on_click()
        def _(event: viser.SceneClickEvent) -> None:
            origin, direction = event.ray_origin, event.ray_direction
            self._later("click", lambda: self.on_scene_click(origin, direction))

    # ================================================================== messages
    def say(self, text: str, level: str = "info") -> None:
        """Show `text` in the status line (and as a notification for warnings / errors)."""
        self.messages.append(text)
        icon = {"info": "", "warn": "⚠️ ", "error": "❌ "}[level]
        model = self.res.model_error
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
        callback thread, and nothing is queued while this thread updates controls itself."""
        if getattr(self._tls, "suspend", False) or self.closed:
            return
        self.events += 1
        try:
            self.worker.ui.submit(lane, lambda _ticket: self._guard(fn))
        except RuntimeError:  # the tab closed meanwhile
            pass

    def _plan_clicked(self) -> None:
        t_click = time.perf_counter()  # the latency shown counts from the click, not from the queue
        self._later("plan-request", lambda: self.request_plan(t_click, force=True))

    def _guard(self, fn) -> None:
        """Run a GUI handler so that bad input shows a message in the tab instead of raising into
        viser: refused / clamped values warn, bad data and missing models are errors, anything else
        is a bug, recorded in `errors` with its traceback."""
        if getattr(self._tls, "suspend", False):
            return
        try:
            with self.lock:
                fn()
        except Refused as e:
            self.say(str(e), "warn")
        except (GNMFormatError, ValueError, ModelUnavailable, FeatureUnavailable, OSError) as e:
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
        if isinstance(e, (GNMFormatError, ValueError, ModelUnavailable, FeatureUnavailable, OSError)):
            self.say(f"{lane} failed: {type(e).__name__}: {e}", "error")
        else:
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

    SELECTION = ("root_dd", "dataset_dd", "split_dd", "traj_dd", "t_slider", "goal_traj_dd", "goal_frame")

    def _remember_selection(self) -> None:
        """The selection controls as the view now shows them (restored when a new selection fails)."""
        out = []
        for name in self.SELECTION:
            h = getattr(self, name)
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

    # ================================================================== story 1: observation
    def start(self) -> None:
        """Initial selection (first dataset / trajectory of the first data folder), on the ui thread."""
        self._later("root", self._selecting(self._on_root))
        self._later("ready", self._greet)

    def _greet(self) -> None:
        with self.lock:
            for w in self.res.model_warnings:
                self.say(f"checkpoint `{self.res.checkpoint}`: {w}", "warn")
            if self.res.model_error:
                self.say("Browse the data; predictions need a checkpoint.", "warn")
            else:
                c, caps = self.res.predictor().cfg, self.res.capabilities()
                head = f"{caps.head} head: K={c.trajectory.num_anchors} candidates" if caps.proposals else "no trajectory head"
                self.say(f"ready · checkpoint `{self.res.checkpoint}` ({c.name}, {head}, N={c.frames.horizon} steps, "
                         f"{c.frames.image_size} px)" + (" · baseline: the notice below says what is off" if caps.missing() else ""))  # fmt: skip

    def _root_path(self) -> str:
        return self._pick(self.root_dd)  # only folders the server listed or let this tab open

    def _root(self):
        return self.res.root(self._root_path())

    def _on_open_folder(self) -> None:
        path = text(self.root_text.value, self.root_text.label).strip()
        if not path:
            raise ValueError("type the path of a GNM folder first")
        p = self.app.allowed_folder(path)  # Refused outside --allow-root (app/main.py)
        self.res.datasets(p)  # raises GNMFormatError naming the folder when it holds no GNM data
        opts = tuple(dict.fromkeys((*self.root_dd.options, str(p))))
        self._set(self.root_dd, options=opts, value=str(p))
        self._on_root()

    def _on_root(self) -> None:
        ds = self.res.datasets(self._root_path()) or ["-"]
        self._set(self.dataset_dd, options=tuple(ds), value=ds[0])
        self._on_dataset()

    def _traj_names(self, dataset: str) -> list[str]:
        root = self._root()
        split = self._pick(self.split_dd, SPLITS)
        splits = ("train", "test") if split == "all" else (split,)
        names: list[str] = []
        for s in splits:
            try:
                names += root.traj_names(dataset, s)
            except GNMFormatError:
                pass
        if not names:  # folders without split files (upstream roots): list the dataset folder
            d = root.root / dataset
            names = safeio.timed(lambda: sorted(p.name for p in d.iterdir() if (p / "traj_data.pkl").is_file()) if d.is_dir() else [], str(d))
        return names

    def _on_dataset(self) -> None:
        ds = self._pick(self.dataset_dd)
        if ds == "-":
            raise GNMFormatError(f"{self._root_path()}: no datasets found")
        names = self._traj_names(ds)
        if not names:
            self._set(self.traj_dd, options=("-",), value="-")
            raise GNMFormatError(f"{self._root_path()}/{ds}: no trajectories in split '{self.split_dd.value}'")
        self._set(self.traj_dd, options=tuple(names), value=names[0])
        self._set(self.goal_traj_dd, options=tuple(names), value=names[0])
        self._on_traj()

    def _on_traj(self) -> None:
        tr = self._load_traj(self._pick(self.traj_dd))
        m = self._context_len()
        t0 = min(m, len(tr) - 1)
        self._set(self.t_slider, max=max(len(tr) - 1, 1), value=t0)
        self._on_goal_traj()
        self._on_timestep()

    def _load_traj(self, name: str) -> Trajectory:
        if name == "-":
            raise GNMFormatError("no trajectory selected")
        return self.res.trajectory(self._root_path(), self._pick(self.dataset_dd), name)

    def _context_len(self) -> int:
        try:
            return self.res.predictor().cfg.frames.context
        except ModelUnavailable:
            return 4

    def _spacing(self, dataset: str) -> tuple[float, str]:
        return self.res.spacing(self._root_path(), dataset)

    def _observation(self) -> Observation:
        tr = self._load_traj(self._pick(self.traj_dd))
        t = self._int(self.t_slider, 0, len(tr) - 1)
        m = self._context_len()
        idx = [max(i, 0) for i in range(t - m, t)]
        ctx = np.stack([self.res.frame(tr.frames[i]) for i in idx])
        spacing, note = self._spacing(tr.dataset)
        ref = scene_ref(tr)
        world = self.res.world(*ref) if ref is not None else None
        pose = np.array([tr.position[t, 0], tr.position[t, 1], tr.yaw[t]])
        cam_note = camera_and_note(tr)[1]  # a meta.json camera the app cannot use, and what it uses instead
        note = "; ".join(n for n in (note, cam_note) if n)
        return Observation(tr, t, ctx, self.res.frame(tr.frames[t]), spacing, pose, world, note)

    def _on_timestep(self) -> None:
        self.obs = self._observation()
        self._reset_teleop()
        self._reset_rollout()
        self._show_observation()
        self._on_goal()

    def _show_observation(self) -> None:
        o = self.obs
        tiles = [*o.context, o.obs]
        self.obs_img.image = views.grid([tiles], [f"{o.traj.name} t={o.t}"])
        self._draw_world(o)
        self._draw_robot(o)
        self._apply_availability(o)
        if o.note and o.note not in self._noted:  # once per tab, not at every timestep
            self._noted.add(o.note)
            self.say(o.note, "warn")

    # ================================================================== what is on, and why
    def _apply_model_caps(self, caps, policies: tuple[str, ...]) -> None:
        """Switch off the controls a baseline checkpoint cannot serve and say why (once per tab)."""
        if caps is None:  # no checkpoint at all: the status line says why, the data views stay on
            return
        lines = caps.missing()
        if lines:
            self.model_notice.content = (f"**This is a baseline / ablation checkpoint** (`{self.res.checkpoint}`), so some features are off:\n\n"
                                         + "\n".join(f"- {ln}" for ln in lines))  # fmt: skip
            self.model_notice.visible = True
        wm = caps.world_model
        self.steps_slider.disabled = not wm
        self.frustums_cb.disabled = not wm
        self.scorer_dd.disabled = len(self.scorer_dd.options) == 1
        if policies == ("unavailable",):
            self.plan_btn.disabled = True
            self.commands["plan"].disabled = True
        for btn in self.tele_btns.values():
            btn.disabled = not wm
        for name, cmd in self.commands.items():
            if name != "plan":
                cmd.disabled = not wm

    def rollout_modes(self, o: Observation) -> tuple[str, ...]:
        """Rollout modes offered for observation `o` (labels of ROLLOUT_MODES)."""
        caps = self.res.capabilities()
        modes = []
        for label, mode in ROLLOUT_MODES.items():
            if mode == "closed_loop" and o.world is None:
                continue  # the next view is rendered from the scene: real robot data has none
            if mode == "imagined" and caps is not None and not caps.world_model:
                continue  # the next view is imagined by the world model
            if mode == "closed_loop" and caps is not None and not (caps.proposals or caps.world_model):
                continue
            modes.append(label)
        return tuple(modes)

    def goal_modes(self, o: Observation) -> tuple[str, ...]:
        """Goal modes offered for `o`: a floor click needs the scene to render the goal view."""
        return tuple(m for m in GOAL_MODES if m != "floor click" or o.world is not None)

    def _apply_availability(self, o: Observation) -> None:
        """Offer only the goal / rollout modes this trajectory (and checkpoint) supports, and show
        the data notice explaining what is off for real robot data (mixed roots: per trajectory)."""
        self._set(self.goal_dd, options=self.goal_modes(o))
        self._set(self.ro_mode, options=self.rollout_modes(o))
        if o.world is not None:
            self.data_notice.visible = False
            self.data_notice.content = ""
            return
        tr = o.traj
        labels = missing_labels(tr)
        no_labels = (f"; **ground-truth {' and '.join(labels)}** (this folder has no {' / '.join(labels)} labels: "
                     "`navwm-label` writes them)" if labels else "")  # fmt: skip
        self.data_notice.content = (
            f"**Real robot data: no 3D scene.** `{tr.dataset}/{tr.name}` has no scene reference (no benchmark meta.json), "
            f"so its recorded path is drawn on a ground plane at z = 0. Off here: **closed-loop rollout** and "
            f"**floor-click goals** (both render new views from the scene){no_labels}. Frames, plans, imagined frames, "
            f"predicted depth / semantics, imagined and replay rollouts and teleop work."
        )
        self.data_notice.visible = True

    # ================================================================== story 2: goal
    def _on_goal_traj(self) -> None:
        name = self._pick(self.goal_traj_dd)
        if name == "-":
            return
        tr = self._load_traj(name)
        self._set(self.goal_frame, max=max(len(tr) - 1, 1), value=self._int(self.goal_frame, 0, len(tr) - 1, fix=False))

    def _on_goal(self) -> None:
        if self.obs is None:
            return
        mode = self._pick(self.goal_dd, self.goal_modes(self.obs))
        self.goal_offset.visible = mode == "later frame"
        self.goal_traj_dd.visible = self.goal_frame.visible = mode == "dataset frame"
        self.goal_hint.visible = mode == "floor click"
        if mode == "floor click":
            self.goal_hint.content = ("Click the floor in the 3D view to place the goal." if self.obs.world is not None
                                      else "Floor clicks need a benchmark scene; this dataset has none.")  # fmt: skip
        self.goal = self._goal(mode)
        self.goal_img.image = views.grid([[self.goal.image if self.goal.image is not None else views.blank_tile(text="no goal")]], [self.goal.label])
        self._draw_goal()
        self._maybe_replan()

    def _goal(self, mode: str) -> Goal:
        o = self.obs
        if mode == "no goal":
            return Goal(None, None, "no goal")
        if mode == "later frame":
            offset = self._int(self.goal_offset, *GOAL_OFFSET)  # -10 would wrap round to a frame near the end
            want = o.t + offset
            last = len(o.traj) - 1
            if want > last:
                self.say(f"goal t+{offset} = frame {want} is beyond the end of {o.traj.name} "
                         f"({len(o.traj)} frames): using its last frame {last}", "warn")  # fmt: skip
                want = last
            return Goal(self.res.frame(o.traj.frames[want]), self._traj_pose(o.traj, want), f"frame {want}", index=want)
        if mode == "dataset frame":
            tr = self._load_traj(self._pick(self.goal_traj_dd))
            i = self._int(self.goal_frame, 0, len(tr) - 1)
            same_world = tr.name == o.traj.name or (scene_ref(tr) is not None and scene_ref(tr) == scene_ref(o.traj))
            return Goal(self.res.frame(tr.frames[i]), self._traj_pose(tr, i) if same_world else None, f"{tr.name} #{i}",
                        index=i if tr.name == o.traj.name and tr.dataset == o.traj.dataset else None)  # fmt: skip
        if mode == "floor click":
            if self.floor_goal is None or o.world is None:
                return Goal(None, None, "click the floor")
            img = o.world.renderer.render(self.floor_goal, intrinsics_of(o.traj)).rgb[0]
            return Goal(img, self.floor_goal.copy(), "floor goal")
        raise ValueError(f"unknown goal mode {mode!r}")

    @staticmethod
    def _traj_pose(tr: Trajectory, i: int) -> np.ndarray:
        return np.array([tr.position[i, 0], tr.position[i, 1], tr.yaw[i]])

    def on_scene_click(self, origin: np.ndarray, direction: np.ndarray) -> None:
        """A click in the 3D view: in "floor click" goal mode, cast it into the scene and place the goal."""
        if self.goal_dd.value != "floor click":
            return
        origin, direction = vector3(origin, "click origin"), vector3(direction, "click direction")
        if not np.linalg.norm(direction) > 0:
            raise Refused("click direction: a zero vector")
        o = self.obs
        if o is None or o.world is None:
            raise ValueError("floor clicks need a benchmark scene (this trajectory has no scene in meta.json)")
        hits = o.world.renderer.cast(origin, direction)
        if not bool(hits.hit[0]):
            raise ValueError("that click hit open sky: click on the floor to place a goal")
        cls = int(o.world.scene.face_class[hits.face[0]])
        if cls not in WALKABLE:
            raise ValueError(f"that click hit {SEMANTIC_CLASSES[cls]}, not the floor: click on the floor to place a goal")
        p = hits.point[0].astype(np.float64)
        # Face the goal camera away from the robot, as if the robot had driven there.
        yaw = float(np.arctan2(p[1] - o.pose[1], p[0] - o.pose[0]))
        self.floor_goal = np.array([p[0], p[1], yaw])
        self.say(f"goal placed on the {SEMANTIC_CLASSES[cls]} at ({p[0]:.2f}, {p[1]:.2f})")
        self._on_goal()

    # ================================================================== stories 3-5: plan
    def _maybe_replan(self) -> None:
        if self._flag(self.auto_cb) and self.res.model_error is None and self.obs is not None:
            self.request_plan(time.perf_counter())

    def _plan_settings(self) -> dict:
        return dict(policy=self._pick(self.policy_dd), scorer=self._pick(self.scorer_dd), top_k=self._int(self.k_slider, *TOP_K),
                    steps=self._int(self.steps_slider, *FLOW_STEPS), seed=self._int(self.seed_num, *SEED))  # fmt: skip

    def request_plan(self, t_click: float, force: bool = False) -> Ticket | None:
        """Submit a plan for the current observation and goal (runs on the worker; newer supersedes)."""
        with self.lock:
            if self.obs is None:
                self.say("select an observation first", "warn")
                return None
            if self.res.model_error is not None:
                self.say(f"cannot plan: {self.res.model_error}", "error")
                return None
            caps = self.res.capabilities()
            if not caps.proposals and (not caps.world_model or self.goal is None or self.goal.image is None):
                self.say("cannot plan: this checkpoint has no trajectory head" + (", and CEM needs a goal image" if caps.world_model
                         else " and no world model"), "warn" if force else "info")  # fmt: skip
                return None
            obs, goal, settings = self.obs, self.goal, self._plan_settings()
        return self.worker.submit("plan", lambda ticket: self._plan_job(ticket, t_click, obs, goal, settings))

    def compute_plan(self, obs: Observation, goal: Goal | None, policy: str, scorer: str, top_k: int, steps: int, seed: int) -> PlanView:
        """One decision through `navwm.eval.planner.make_plan` (or, without a goal / planner, the
        model's goal-free proposals), plus the reasoning heads' depth and semantics of the proposals."""
        p = self.res.predictor()
        caps = self.res.capabilities()
        goal_img = goal.image if goal is not None else None
        view_kw: dict = {}
        res = None
        try:
            pl = backends.planner()
        except FeatureUnavailable as e:
            pl, why_not = None, f"planner unavailable: {e}"
        else:
            why_not = "no goal image: the planner needs one, so these are the model's goal-free proposals ranked by intent"
        if pl is not None and goal_img is not None:
            cem_scorer = scorer if scorer in ("latent", "ssim", "psnr") else "latent"
            cfg = pl.PlannerConfig(scorer=scorer, top_k=top_k, steps=steps, seed=seed)
            cem = pl.CEMConfig(scorer=cem_scorer, steps=steps, seed=seed)
            try:
                res = pl.make_plan(p, obs.context, obs.obs, goal_img, policy, obs.spacing, cfg, cem, rng=np.random.default_rng(seed))
            except pl.PlannerError as e:
                why_not = f"{policy} planner cannot run on this checkpoint: {e}"
        if res is None and not caps.proposals:
            raise ValueError(f"nothing to show: {why_not}; this checkpoint has no trajectory head, so there are no goal-free proposals")
        enc = res.encoded if res is not None else None
        # The reasoning heads (depth, semantics) and, when the planner did not imagine the proposals, the imagination.
        # Foresight brings its own imagined frames; the raw policies imagined nothing, so their proposals
        # are imagined here for display only (when there is a world model); CEM samples are not proposals
        # (no reasoning maps for them), so CEM needs no proposal pass at all.
        pred = None
        if res is None or res.planner != "cem":
            imagine = caps.world_model and (res is None or res.planner in ("sample", "intent") or res.frames is None)
            pred = p.predict(obs.context, obs.obs, goal_img, spacing=obs.spacing, imagine=imagine, reason=caps.reasoning,
                             steps=steps, seed=seed, encoded=enc)  # fmt: skip
        timings = dict(pred.timings_ms) if pred is not None else {}
        anchors = pred.anchors if pred is not None else (p.model.trajectory.anchors.cpu().numpy() if caps.anchors else None)
        if res is None:
            view_kw = dict(planner="none", candidates=pred.waypoints, probs=pred.probs, frames=pred.frames,
                           depth=pred.depth, semantic=pred.semantic, explanation=why_not,
                           prior_frames=pred.prior_frames, prior_visible=pred.prior_visible)  # fmt: skip
        elif res.planner == "cem":
            view_kw = dict(planner="cem", candidates=res.candidates, probs=None, frames=res.frames, chosen=res.index,
                           scores=res.scores, scorer=res.scorer, explanation=res.explanation)  # fmt: skip
        else:
            frames = res.frames if res.frames is not None else pred.frames
            src = res.prediction if res.frames is not None and res.prediction is not None else pred
            view_kw = dict(planner=res.planner, candidates=res.candidates, probs=res.probs, frames=frames, depth=pred.depth,
                           semantic=pred.semantic, chosen=res.index, scores=res.scores, scorer=res.scorer,
                           explanation=res.explanation, prior_frames=src.prior_frames, prior_visible=src.prior_visible)  # fmt: skip
            if res.prediction is not None:
                timings.update({f"planner_{k}": v for k, v in res.prediction.timings_ms.items()})
        if res is not None:
            timings["planner_wall"] = res.cost.wall_ms
        cand = view_kw.pop("candidates")
        c, n = cand.shape[:2]
        xy, yaw = to_world((cand[..., :2] * obs.spacing).reshape(-1, 2), cand[..., 2].reshape(-1), obs.pose[:2], float(obs.pose[2]))
        view = PlanView(obs=obs, goal=goal, candidates=cand, anchors=anchors, world_xy=xy.reshape(c, n, 2),
                        world_yaw=yaw.reshape(c, n), timings=timings, **view_kw)  # fmt: skip
        if obs.world is not None and view.planner != "cem":  # what the real scene shows at every candidate pose
            poses = np.concatenate([view.world_xy.reshape(-1, 2), view.world_yaw.reshape(-1, 1)], axis=1)
            sim = obs.world.renderer.render(poses, intrinsics_of(obs.traj)).rgb
            view.sim_frames = sim.reshape(c, n, *sim.shape[1:])
        return view

    def _plan_job(self, ticket: Ticket, t_click: float, obs: Observation, goal: Goal, settings: dict) -> None:
        caps = self.res.capabilities()
        what = (f"imagining the candidates ({settings['steps']} flow steps)" if caps is None or caps.world_model
                else "ranking the proposals by intent (no world model)")  # fmt: skip
        note = self.client.add_notification("Planning", f"{settings['policy']}: {what}…", loading=True, with_close_button=False)
        try:
            t0 = time.perf_counter()
            superseded = lambda: not self.worker.is_current(ticket)  # noqa: E731
            # Wait in line for the shared model (FIFO over all tabs), leave the line when superseded,
            # and stop between two network calls when a newer plan of this tab comes in.
            if not self.res.model_lock.acquire(abandon=superseded):
                return
            try:
                if superseded():
                    return
                with cancellable(superseded):
                    view = self.compute_plan(obs, goal, **settings)
            finally:
                self.res.model_lock.release()
            if not self.worker.is_current(ticket):
                return
            with self.lock:
                self.plan = view
                first = view.chosen if view.chosen is not None else int(np.argmax(view.rank_key))
                self._set(self.cand_slider, max=max(len(view.candidates) - 1, 1), value=first)
                self._draw_plan(view)
                self._show_candidate()
                self.client.flush()
                t3 = time.perf_counter()
                view.timings.update(queue=1e3 * (t0 - t_click), compute=1e3 * (t3 - t0), sent=1e3 * (t3 - t_click))
                self.last_plan_ms = dict(view.timings)
                self.plan_count += 1
                frames = 0 if view.frames is None else int(np.prod(view.frames.shape[:2]))
                imag = view.timings.get("planner_imagine", view.timings.get("imagine", 0.0))
                per_frame = imag / max(frames, 1)
                if not frames:
                    self.latency_md.content = (f"**{view.timings['sent']:.0f} ms** click → plan sent · nothing imagined "
                                               f"({view.planner} on the '{view.scorer or 'intent'}' scorer, no world model)")  # fmt: skip
                else:
                    self.latency_md.content = (
                        f"**{view.timings['sent']:.0f} ms** click → all {frames} imagined frames sent · "
                        f"planner {view.timings.get('planner_wall', 0):.0f} ms · imagine {imag:.0f} ms = "
                        f"**{per_frame:.1f} ms / imagined frame** · reasoning + sim {view.timings['compute'] - view.timings.get('planner_wall', 0):.0f} ms"
                    )
        finally:
            note.remove()

    def _redraw_plan(self) -> None:
        if self.plan is not None:
            self._draw_plan(self.plan)

    def _shown(self, view: PlanView) -> list[int]:
        """Candidates drawn: the top-K by score (CEM) or intent probability, plus the planner's choice."""
        order = list(np.argsort(-np.asarray(view.rank_key), kind="stable"))
        keep = order[: self._int(self.k_slider, *TOP_K, fix=False)]
        if view.chosen is not None and view.chosen not in keep:
            keep.append(view.chosen)
        return [int(i) for i in keep]

    def _label(self, view: PlanView, k: int) -> str:
        s = f"c{k}"
        if view.probs is not None:
            s += f" p={view.probs[k]:.2f}"
        if view.scores is not None and np.isfinite(view.scores[k]):
            s += f" s={view.scores[k]:.3g}"
        return ("* " if k == view.chosen else "") + s

    def _draw_plan(self, view: PlanView) -> None:
        o = view.obs
        scene = self.client.scene
        colors = views.intent_colors(view.probs if view.probs is not None else np.exp(np.clip(view.rank_key - view.rank_key.max(), -30, 0)))
        shown = self._shown(view)
        scene.remove_by_name("/plan")
        scene.add_frame("/plan", show_axes=False)
        k_int = intrinsics_of(o.traj)
        cam_h = self._camera_height(o)
        for k in shown:
            chosen = k == view.chosen
            col = (255, 80, 40) if chosen else tuple(int(c) for c in colors[k])
            pts = np.concatenate([o.pose[None, :2], view.world_xy[k]], axis=0)  # (N+1, 2)
            pts3 = np.concatenate([pts, np.full((len(pts), 1), PATH_Z + 0.01 * chosen)], axis=1)
            scene.add_spline_catmull_rom(f"/plan/cand_{k}", pts3, color=col, thickness=0.09 if chosen else 0.04)
            scene.add_label(f"/plan/label_{k}", self._label(view, k), position=tuple(pts3[-1] + [0, 0, 0.25]))
            if self._flag(self.frustums_cb) and view.frames is not None:
                f = view.frames.shape[1]
                for j in range(f):
                    jj = j if f == view.world_xy.shape[1] else view.world_xy.shape[1] - 1  # CEM: end frames only
                    x, y = view.world_xy[k, jj]
                    scene.add_camera_frustum(
                        f"/plan/imagined/c{k}_{j}", fov=np.deg2rad(k_int.vfov_deg), aspect=k_int.width / k_int.height,
                        scale=0.18, image=view.frames[k, j], color=col, wxyz=views.camera_wxyz(view.world_yaw[k, jj]),
                        position=(x, y, cam_h),
                    )  # fmt: skip
        # Anchor codebook: the K anchor targets (spacing units, robot frame) as points in the world
        # (only the anchor head has one; gmm / diffusion / regression baselines draw none).
        if view.anchors is not None:
            a_xy, _ = to_world(view.anchors * o.spacing, np.zeros(len(view.anchors)), o.pose[:2], float(o.pose[2]))
            scene.add_point_cloud("/plan/anchors", np.concatenate([a_xy, np.full((len(a_xy), 1), PATH_Z)], 1).astype(np.float32),
                                  colors=(240, 240, 240), point_size=0.12, point_shape="diamond")  # fmt: skip
        # Every shown candidate's imagined frames go to the page as one image (rows ordered as ranked).
        if view.frames is not None:
            if view.frames.shape[1] == 1:  # CEM end frames: 8 per row
                tiles = [view.frames[k, 0] for k in shown]
                rows = [tiles[i : i + 8] for i in range(0, len(tiles), 8)]
                labels = [self._label(view, shown[i]) for i in range(0, len(tiles), 8)]
            else:
                rows = [list(view.frames[k]) for k in shown]
                labels = [self._label(view, k) for k in shown]
            self.foresight_img.image = views.grid(rows, labels, size=64)
        else:
            self.foresight_img.image = views.blank_tile(text="no world model")
        probs = view.probs if view.probs is not None else np.zeros(len(view.candidates))
        self.chart.figure = views.score_figure(view.scores, probs, view.chosen, view.scorer)
        chosen = f"**chosen: c{view.chosen}** ({view.planner})" if view.chosen is not None else "**no planner choice**"
        self.why_md.content = f"{chosen} · scorer: `{view.scorer or 'n/a'}`\n\n{view.explanation}"

    def _on_candidate(self) -> None:
        if self.plan is not None:
            self._show_candidate()

    def _show_candidate(self) -> None:
        view = self.plan
        o = view.obs
        k = self._int(self.cand_slider, 0, len(view.candidates) - 1)
        n = view.candidates.shape[1]
        tr, t = o.traj, o.t
        have_future = t + n < len(tr)
        rows, labels = [], []
        if view.frames is not None:
            rows.append(list(view.frames[k]))
            labels.append(f"imagined c{k}")
        if view.prior_frames is not None and k < len(view.prior_frames):
            # What the geometry alone gives (the current frame moved by the predicted depth), its holes
            # in magenta: the difference to the row above is what the world model added.
            rows.append(list(views.mark_holes(view.prior_frames[k], view.prior_visible[k])))
            labels.append("depth warp (holes)")
        real_depth = real_sem = real_feat = None
        if have_future:
            rows.append([self.res.frame(tr.frames[t + j]) for j in range(1, n + 1)])
            labels.append("recorded t+1..")
            if tr.depth is not None:
                real_depth = [self.res.depth(tr.depth[t + j]) for j in range(1, n + 1)]
            if tr.semantic is not None:
                real_sem = [self.res.semantic(tr.semantic[t + j]) for j in range(1, n + 1)]
            if tr.semantic_features is not None:  # navwm-label's SAM features (real robot data)
                real_feat = np.stack([self.res.semantic_features(tr.semantic_features[t + j]) for j in range(1, n + 1)])
        if view.sim_frames is not None:
            rows.append(list(view.sim_frames[k]))
            labels.append(f"scene at c{k} poses")
        valid = [d[d > 0] for d in (real_depth or [])]
        far = float(np.percentile(np.concatenate(valid), 95)) if valid and sum(len(v) for v in valid) else None
        if view.depth is not None:
            rows.append([views.colorize_depth(d, far) for d in view.depth[k]])
            labels.append("pred depth")
        if real_depth is not None:
            rows.append([views.colorize_depth(d, far) for d in real_depth])
            labels.append("real depth")
        sem = view.semantic[k] if view.semantic is not None and view.semantic.ndim == 4 else None
        if sem is not None:
            rows.append([views.colorize_semantic(s) for s in sem])
            labels.append("pred semantics")
        if real_sem is not None:
            rows.append([views.colorize_semantic(s) for s in real_sem])
            labels.append("real semantics")
        feat = view.semantic[k] if view.semantic is not None and view.semantic.ndim == 5 else None  # (N, S, r, r)
        # A real-data checkpoint predicts SAM-like features, not classes; predicted and labelled maps of
        # the same shape share one PCA projection so their colours compare.
        if feat is not None and real_feat is not None and feat.shape[1:] == real_feat.shape[1:]:
            both = views.colorize_features(np.concatenate([feat, real_feat]))
            rows += [list(both[: len(feat)]), list(both[len(feat) :])]
            labels += ["pred features (PCA)", "real features (PCA)"]
        else:
            for maps, name in ((feat, "pred features (PCA)"), (real_feat, "real features (PCA)")):
                if maps is not None:
                    rows.append(list(views.colorize_features(maps)))
                    labels.append(name)
        self.cand_img.image = views.grid(rows, labels) if rows else views.blank_tile(text="nothing")
        lines = [f"**{self._label(view, k)}**" + (" · **chosen by the planner**" if k == view.chosen else "")]
        if have_future:
            gt = future_waypoints(tr.position, tr.yaw, t, n, o.spacing)
            err = float(ate(view.candidates[k], gt))
            lines.append(f"ATE vs recorded path {err:.2f} spacing units: "
                         + ("follows the recorded path" if err < 1.0 else "leaves the recorded path (recorded frames shown for reference)"))  # fmt: skip
        else:
            lines.append(f"the recorded path ends before t+{n}: no real future frames")
        missing = missing_labels(tr)
        if missing:
            lines.append(f"this dataset has no {' and no '.join(missing)} (upstream GNM data): the real {' / '.join(missing)} rows are left out")
        if view.depth is None:
            lines.append("predicted depth / semantics: n/a (" + ("CEM samples are not model proposals" if view.planner == "cem"
                                                                 else "this checkpoint has no reasoning head") + ")")  # fmt: skip
        self.cand_md.content = "\n\n".join(lines)
        if sem is None and real_sem is None and (feat is not None or real_feat is not None):
            self.legend.content = ('<div style="font-size:11px">semantic features (SAM-like, no classes): '
                                   "colours are their first three principal components</div>")  # fmt: skip
        else:
            present = None if sem is None else np.concatenate([sem.ravel(), *(s.ravel() for s in (real_sem or []))])
            self.legend.content = views.semantic_legend_html(present)
        pts = np.concatenate([o.pose[None, :2], view.world_xy[k]], 0)
        self.client.scene.add_spline_catmull_rom("/plan/inspected", np.concatenate([pts, np.full((len(pts), 1), PATH_Z + 0.02)], 1),
                                                 color=(255, 255, 255), thickness=0.025)  # fmt: skip

    # ================================================================== 3D helpers
    def _draw_world(self, o: Observation) -> None:
        scene = self.client.scene
        # Benchmark trajectories share their scene's mesh; real robot data gets a ground plane per
        # trajectory (each one is in its own odometry frame, so the plane is fitted to its path).
        if o.world is not None:
            key = ("scene", o.traj.dataset, scene_ref(o.traj))
        else:
            key = ("plane", str(o.traj.directory), o.traj.dataset, o.traj.name)
        if key != self._scene_key:
            scene.remove_by_name("/world")
            if o.world is not None:
                scene.add_mesh_trimesh("/world/mesh", o.world.mesh)
            else:
                verts, faces, centre, size = ground_plane(o.traj.position)
                scene.add_mesh_simple("/world/ground", verts, faces, color=GROUND_RGB, side="double", flat_shading=True,
                                      cast_shadow=False, receive_shadow=False)  # fmt: skip
                scene.add_grid("/world/grid", width=size, height=size, position=(centre[0], centre[1], 0.002), cell_size=1.0,
                               section_size=10.0, cell_color=(170, 166, 156), section_color=(120, 116, 108), shadow_opacity=0.0)  # fmt: skip
            self._scene_key = key
            self._camera_set = False
        # Recorded path of the trajectory: past (grey) and future (green).
        t = o.t
        pos = o.traj.position
        z = np.full((len(pos), 1), PATH_Z)
        p3 = np.concatenate([pos, z], 1)
        scene.remove_by_name("/obs/past")
        scene.remove_by_name("/obs/future")
        if t > 0:
            seg = np.stack([p3[:t], p3[1 : t + 1]], 1)
            scene.add_line_segments("/obs/past", seg, colors=(150, 150, 150), thickness=0.04)
        if t < len(pos) - 1:
            seg = np.stack([p3[t:-1], p3[t + 1 :]], 1)
            scene.add_line_segments("/obs/future", seg, colors=(40, 200, 90), thickness=0.05)
        if not self._camera_set:
            self._aim = o.pose.copy()
            self._aim_camera()
            # A freshly loaded page applies its own initial camera after the first messages, later the
            # busier the machine; aim again after a while, as long as the page's camera is not where
            # this view put it (nudged by 1 mm: viser skips a camera update equal to its last one).
            pose = o.pose.copy()
            for delay in REAIM_DELAYS_S:
                timer = threading.Timer(delay, lambda: self._reaim(pose))
                timer.daemon = True
                timer.start()

    def _reaim(self, pose: np.ndarray) -> None:
        with self.lock:
            if self.closed or self.obs is None or self._aim is not None or not np.allclose(self.obs.pose, pose):
                return  # the tab closed, an aim is still pending, or another view is up by now
            target = self._camera_target(pose)[1]
            try:
                if np.linalg.norm(np.asarray(self.client.camera.position) - target) < 0.5:
                    return  # the page kept this view's camera
                self._aim = pose + np.array([1e-3, 0.0, 0.0])
                self._aim_camera()
            except Exception:  # the tab may have closed meanwhile
                pass

    @staticmethod
    def _camera_target(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(look_at, position) of the overview camera: behind and high above the robot at `pose`."""
        x, y, yaw = (float(v) for v in pose)
        look_at = np.array([x + np.cos(yaw) * 2, y + np.sin(yaw) * 2, 0.0])
        position = np.array([x - 4.0 * np.cos(yaw), y - 4.0 * np.sin(yaw), 12.0])  # high: walls and shelves do not block
        return look_at, position

    def _aim_camera(self) -> None:
        """Look at the robot from behind and above. The browser reports its camera only after it has
        connected, and viser's camera handle needs that first report, so an early aim waits for it.
        The first view of the app also becomes the server's initial camera: the pose later pages start
        from (each starts on the same first trajectory) and the one "Reset view" returns to."""
        cam = self.client.camera
        if self._aim is None:
            return
        look_at, position = self._camera_target(self._aim)
        self.app.set_initial_camera(look_at, position)
        if cam.update_timestamp == 0.0:
            return
        self._aim = None
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = tuple(position)  # viser moves look_at along with the position: set it after
        cam.look_at = tuple(look_at)
        self._camera_set = True

    def _camera_height(self, o: Observation) -> float:
        """Metres above the floor of the robot camera: the scene's, else the checkpoint's training value."""
        if o.world is not None:
            return float(o.world.scene.camera_height)
        try:
            return float(self.res.predictor().cfg.frames.camera_height)
        except ModelUnavailable:
            return 0.5

    def _frustum(self, name: str, o: Observation, pose: np.ndarray, image: np.ndarray, color, scale: float = 0.35) -> None:
        k = intrinsics_of(o.traj)
        h = self._camera_height(o)
        self.client.scene.add_camera_frustum(name, fov=np.deg2rad(k.vfov_deg), aspect=k.width / k.height, scale=scale,
                                             image=np.ascontiguousarray(image), color=color, wxyz=views.camera_wxyz(pose[2]),
                                             position=(pose[0], pose[1], h))  # fmt: skip

    def _draw_robot(self, o: Observation) -> None:
        self._frustum("/obs/robot", o, o.pose, o.obs, (255, 200, 0), 0.45)
        self.client.scene.add_icosphere("/obs/robot_base", radius=0.15, color=(255, 200, 0),
                                        position=(o.pose[0], o.pose[1], 0.15))  # fmt: skip

    def _draw_goal(self) -> None:
        scene = self.client.scene
        scene.remove_by_name("/goal")
        g, o = self.goal, self.obs
        if g is None or g.pose is None:
            return
        scene.add_icosphere("/goal/marker", radius=0.22, color=(230, 40, 200), position=(g.pose[0], g.pose[1], 0.22))
        if g.image is not None:
            self._frustum("/goal/view", o, g.pose, g.image, (230, 40, 200), 0.35)

    # ================================================================== story 7: teleop
    def _reset_teleop(self) -> None:
        self.worker.cancel("teleop")
        self.teleop = None
        self.teleop_frames = []
        self.teleop_steps = 0
        self.client.scene.remove_by_name("/teleop")

    def request_teleop(self, action: str) -> Ticket | None:
        if action != "reset" and action not in TELEOP_ACTIONS:
            self.say(f"unknown teleop action {action!r}", "error")
            return None
        if action == "reset":
            with self.lock:
                self._reset_teleop()
                self.tele_md.content = "_back to reality: next action starts from the recorded frame_"
                if self.obs is not None:
                    self.tele_img.image = views.grid([[self.obs.obs, self.obs.obs]], ["reality"])
            return None
        if self.res.model_error is not None:
            self.say(f"cannot drive: {self.res.model_error}", "error")
            return None
        if not self.res.capabilities().world_model:
            self.say("cannot drive: teleop imagines every frame and this checkpoint has no world model (world_model.enabled = false)", "warn")
            return None
        return self.worker.submit("teleop", lambda ticket: self._teleop_job(ticket, action, time.perf_counter()))

    def _teleop_job(self, ticket: Ticket, action: str, t_req: float) -> None:
        p = self.res.predictor()
        with self.lock:
            o = self.obs
            if o is None:
                return
            session = self.teleop
            steps, seed = self._int(self.steps_slider, *FLOW_STEPS), self._int(self.seed_num, *SEED)
        if session is None:
            # Encoded without the tab's lock: waiting in line for the model must not block the tab's GUI.
            with self.res.model_lock:
                session = p.teleop(o.context, o.obs, spacing=o.spacing, steps=steps)
            with self.lock:
                if self.obs is not o:  # the observation changed meanwhile: this drive is stale
                    return
                self.teleop = session
                self.teleop_origin = o.pose.copy()
                self.teleop_frames = []
                self.teleop_t0 = time.perf_counter()
                self.teleop_steps = 0
        t0 = time.perf_counter()
        with self.res.model_lock:
            frame = session.imagine(TELEOP_ACTIONS[action], seed=seed + len(session.path))
        dt = time.perf_counter() - t0
        with self.lock:
            if session is not self.teleop:  # reset while imagining
                return
            local = session.pose  # (x, y, yaw) in spacing units in the start frame
            xy, yaw = to_world(local[None, :2] * o.spacing, np.array([local[2]]), self.teleop_origin[:2], float(self.teleop_origin[2]))
            pose = np.array([xy[0, 0], xy[0, 1], yaw[0]])
            real = o.world.renderer.render(pose, intrinsics_of(o.traj)).rgb[0] if o.world is not None else None
            self.teleop_frames.append(frame)
            self.teleop_steps += 1
            elapsed = time.perf_counter() - self.teleop_t0
            self.teleop_fps = self.teleop_steps / max(elapsed, 1e-9)
            self.tele_img.image = views.grid([[frame, real if real is not None else views.blank_tile(text="no scene")]],
                                             [f"step {self.teleop_steps} ({action})"])  # fmt: skip
            path = np.asarray(session.path)  # (S, 3) start frame
            pxy, _ = to_world(path[:, :2] * o.spacing, path[:, 2], self.teleop_origin[:2], float(self.teleop_origin[2]))
            p3 = np.concatenate([pxy, np.full((len(pxy), 1), PATH_Z + 0.03)], 1)
            if len(p3) >= 2:
                self.client.scene.add_line_segments("/teleop/path", np.stack([p3[:-1], p3[1:]], 1), colors=(0, 170, 255), thickness=0.06)
            self._frustum("/teleop/robot", o, pose, frame, (0, 170, 255), 0.4)
            self.client.flush()
            self.tele_md.content = (f"step {self.teleop_steps}: {1e3 * dt:.0f} ms per imagined frame "
                                    f"({1.0 / max(dt, 1e-9):.1f} frames/s model, {self.teleop_fps:.1f} frames/s served) · "
                                    f"pose x={pose[0]:.2f} y={pose[1]:.2f} yaw={np.rad2deg(pose[2]):.0f}°")  # fmt: skip

    # ================================================================== story 6: rollout
    def request_rollout(self, command: str) -> Ticket | None:
        """step / play / pause / reset of a rollout through `navwm.eval.rollout` (runs on the worker)."""
        try:
            backends.rollout()
        except FeatureUnavailable as e:
            self.ro_md.content = f"**rollouts unavailable**: {e}"
            self.say(f"rollouts unavailable: {e}", "warn")
            return None
        if command == "pause":
            self.playing = False
            return None
        if command == "reset":
            with self.lock:
                self._reset_rollout()
            return None
        if command not in ("step", "play"):
            self.say(f"unknown rollout command {command!r}", "error")
            return None
        with self.lock:
            label = self._pick(self.ro_mode, tuple(ROLLOUT_MODES))
            mode = ROLLOUT_MODES[label]
            if mode != "replay" and self.res.model_error is not None:
                self.say(f"cannot roll out: {self.res.model_error}", "error")
                return None
            if self.obs is not None and label not in self.rollout_modes(self.obs):
                why = ("it renders each new view from the 3D scene and this trajectory has none (real robot data)" if mode == "closed_loop"
                       else "this checkpoint cannot serve it (see the notice at the top)")  # fmt: skip
                self.say(f"no {label} rollout here: {why}", "warn")
                return None
        self.playing = command == "play"
        return self.worker.submit("rollout", lambda ticket: self._rollout_job(ticket))

    def _reset_rollout(self) -> None:
        self.playing = False
        self.worker.cancel("rollout")
        self.rollout, self.rollout_log = None, []
        self.client.scene.remove_by_name("/rollout")
        self.ro_md.content = "_no rollout: Step or Play starts one from the chosen observation toward the goal_"

    def _start_rollout(self):
        ro = backends.rollout()
        mode = ROLLOUT_MODES[self._pick(self.ro_mode, self.rollout_modes(self.obs))]
        s = self._plan_settings()
        data = backends.episode_from_selection(self.obs, self.goal, mode)  # ValueError says why not
        pl = backends.planner()
        cem_scorer = s["scorer"] if s["scorer"] in ("latent", "ssim", "psnr") else "latent"
        cfg = ro.RolloutConfig(
            mode=mode, policy=s["policy"], execute=self._int(self.ro_execute, *EXECUTE), seed=s["seed"],
            planner=pl.PlannerConfig(scorer=s["scorer"], top_k=s["top_k"], steps=s["steps"], seed=s["seed"]),
            cem=pl.CEMConfig(scorer=cem_scorer, steps=s["steps"], seed=s["seed"]),
        )  # fmt: skip
        predictor = None if mode == "replay" else self.res.predictor()
        return ro.start_rollout(data, predictor, cfg)

    def _rollout_job(self, ticket: Ticket) -> None:
        ro = backends.rollout()
        with self.lock:
            if self.obs is None:
                return
            if self.rollout is None or self.rollout.done and not self.rollout_log:
                self.rollout, self.rollout_log = self._start_rollout(), []
                self.client.scene.remove_by_name("/rollout")
            st = self.rollout
            o = self.obs
        while True:
            if st.done:
                with self.lock:
                    self.playing = False
                    self.ro_md.content += " · _finished: Reset to start again_"
                return
            t0 = time.perf_counter()
            with self.res.model_lock:
                ro.step(st)
            dt = time.perf_counter() - t0
            if not self.worker.is_current(ticket) or st is not self.rollout:
                return
            summary = ro.summarize(st)
            with self.lock:
                rec = {"step": st.steps, "decision": st.decisions, "pose": st.pose.copy(), "frame": st.history[-1],
                       "ate": summary["ate"], "rpe": summary["rpe"], "distance_to_goal_m": summary["final_distance_m"],
                       "success": summary["success"], "collisions": summary["collisions"], "done": st.done,
                       "reason": summary["reason"], "decision_ms": 1e3 * dt}  # fmt: skip
                if st.last_plan is not None and st.config.mode != "replay":
                    lp = st.last_plan
                    rec.update(candidates=lp.candidates, scores=lp.scores, chosen=lp.index, probs=lp.probs,
                               explanation=lp.explanation)  # fmt: skip
                self.rollout_log.append(rec)
                self._draw_rollout(o, st, rec)
            if not self.playing or st.done:
                if st.done:
                    self.playing = False
                return

    def _draw_rollout(self, o: Observation, st, rec: dict) -> None:
        scene = self.client.scene
        ex = np.stack(st.path)  # (S+1, 3) executed world poses
        p3 = np.concatenate([ex[:, :2], np.full((len(ex), 1), PATH_Z + 0.04)], 1)
        if len(p3) >= 2:
            scene.add_line_segments("/rollout/path", np.stack([p3[:-1], p3[1:]], 1), colors=(255, 140, 0), thickness=0.07)
        gt = np.asarray(st.data.gt_poses)
        g3 = np.concatenate([gt[:, :2], np.full((len(gt), 1), PATH_Z + 0.035)], 1)
        scene.add_line_segments("/rollout/reference", np.stack([g3[:-1], g3[1:]], 1), colors=(40, 200, 90), thickness=0.03)
        self._frustum("/rollout/robot", o, ex[-1], rec["frame"], (255, 140, 0), 0.4)
        self.ro_img.image = views.grid([[rec["frame"], st.data.goal_frame]], [f"step {rec['step']} | goal"])

        def f(x):
            return "n/a" if x is None or not np.isfinite(x) else f"{x:.3f}"

        status = "**success**" if rec["success"] else (f"**stopped: {rec['reason']}**" if rec["done"] else "running")
        self.ro_md.content = (
            f"**{st.config.mode}** · step {rec['step']} / budget {st.budget} · decisions {st.decisions} · {status}\n\n"
            f"ATE {f(rec['ate'])} · RPE {f(rec['rpe'])} (spacing units) · distance to goal {rec['distance_to_goal_m']:.2f} m · "
            f"collisions {rec['collisions']} · {rec['decision_ms']:.0f} ms / decision"
        )
        self.client.flush()

    # ================================================================== story 9: export
    def export(self, kind: str) -> tuple[bytes, bytes]:
        """Send the current rollout (or, without one, the teleop drive) as a video + JSON download."""
        if self.rollout_log:
            frames = [r["frame"] for r in self.rollout_log if r.get("frame") is not None]
            record = {"kind": "rollout", "mode": self.rollout.config.mode if self.rollout else None,
                      "goal_pose": self.rollout.data.goal_pose if self.rollout else None,
                      "reference_poses": self.rollout.data.gt_poses if self.rollout else None,
                      "steps": [{k: v for k, v in r.items() if k != "frame"} for r in self.rollout_log]}  # fmt: skip
        elif self.teleop_frames:
            frames = list(self.teleop_frames)
            record = {"kind": "teleop", "path_spacing_units": np.asarray(self.teleop.path) if self.teleop else []}
        else:
            raise ValueError("nothing to export yet: step a rollout (or drive in Teleop) first")
        if self.plan is not None:
            pv = self.plan
            record["plan"] = {"planner": pv.planner, "candidates": pv.candidates, "probs": pv.probs, "chosen": pv.chosen,
                              "scores": pv.scores, "scorer": pv.scorer, "world_xy": pv.world_xy, "world_yaw": pv.world_yaw}  # fmt: skip
        if self.obs is not None:
            record["observation"] = {"dataset": self.obs.traj.dataset, "trajectory": self.obs.traj.name, "t": self.obs.t,
                                     "pose": self.obs.pose, "spacing_m": self.obs.spacing}  # fmt: skip
        video = views.encode_video(frames, kind)
        js = views.dumps(record).encode()
        stem = f"navwm_{record['kind']}_{int(time.time())}"
        self.client.send_file_download(f"{stem}.{kind}", video)
        self.client.send_file_download(f"{stem}.json", js)
        self.say(f"exported {len(frames)} frames as {stem}.{kind} and {stem}.json")
        return video, js

    def close(self) -> None:
        self.closed = True
        self.playing = False
        self.worker.close()  # a running plan sees its ticket superseded and stops at its next network call

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until the tab's ui and model threads are both idle (tests, bench)."""
        return self.worker.wait_idle(timeout)


def missing_labels(tr: Trajectory) -> list[str]:
    """Which ground-truth label kinds a trajectory lacks: "depth", "semantics" (class ids or
    navwm-label feature maps both count as semantics)."""
    out = []
    if tr.depth is None:
        out.append("depth")
    if tr.semantic is None and tr.semantic_features is None:
        out.append("semantics")
    return out


def planner_options(pl, caps) -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """(policies, scorers, default scorer) the checkpoint supports (`caps`: app.resources.Capabilities,
    None without a checkpoint: everything is listed and planning says why it cannot run)."""
    policies, scorers = tuple(pl.POLICIES), tuple(pl.SCORERS)
    if caps is not None:
        if not caps.world_model:  # nothing can be imagined: the proposals ranked by their own probabilities
            policies = tuple(p for p in policies if p != "cem")
            scorers = ("intent",)
        if not caps.proposals:  # no candidates to rank: only CEM's sampled action sequences
            policies = tuple(p for p in policies if p == "cem")
            scorers = tuple(sc for sc in scorers if sc in ("latent", "ssim", "psnr"))
        if not policies or not scorers:
            return ("unavailable",), ("unavailable",), "unavailable"
    return policies, scorers, pl.DEFAULT_SCORER if pl.DEFAULT_SCORER in scorers else scorers[0]


def ground_plane(position: np.ndarray, margin: float = 5.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A square ground quad at z = 0 under a recorded path (T, 2) metres, `margin` metres (at least
    20 % of the path's extent) beyond it -> vertices (4, 3) float32, faces (2, 3), centre (2,), side."""
    pos = np.asarray(position, np.float64)
    lo, hi = pos.min(0), pos.max(0)
    extent = float(max(hi - lo))
    size = extent + 2.0 * max(margin, 0.2 * extent)
    c = (lo + hi) / 2.0
    h = size / 2.0
    verts = np.array([[c[0] - h, c[1] - h, 0.0], [c[0] + h, c[1] - h, 0.0], [c[0] + h, c[1] + h, 0.0], [c[0] - h, c[1] + h, 0.0]], np.float32)
    return verts, np.array([[0, 1, 2], [0, 2, 3]], np.uint32), c, size
