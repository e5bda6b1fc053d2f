"""The Plan tab (issue 6 stories 3-5; issue 16 items 1-2; issue 15): one decision of the chosen planner
on the current observation and goal, drawn as it arrives.

`navwm.explore.decide` runs on the tab's model worker and hands over the chosen candidate as soon as
its frames are decoded: its path, frustums and the large first-person view go to the page first
(`_show_first`), everything else (the other candidates, their frames, world reasoning's depth /
semantics, what the scene shows at their poses) after. Off that path (issue 15): the observation
and goal are VAE-encoded once, when they are selected (`prepare`, a job of its own on the model
worker), and every plan of them reuses it; a plan's networks run on all cores
(`AppConfig.plan_threads`, see app.scheduling.torch_threads); the scene renders the candidates'
poses on a thread of its own while the other candidates are drawn. In 3D only the chosen and the selected candidate carry a label; the others are in the
legend of the panel; a click on a candidate's end knob or imagined frames selects it (its label
moves there). The first-person view (a viser panel of its own, docked left, three sizes) shows
the observation with every candidate's path projected into it (the robot camera's pinhole model),
the selected candidate's imagined frame, the scene (or the recording) at the same pose, the warp
prior and predicted depth / semantics, upscaled nearest-neighbour so model pixels stay sharp.
"""

from __future__ import annotations

import time

import numpy as np
import viser

from app import views
from app.resources import intrinsics_of
from app.scheduling import Background, cancellable, torch_threads
from app.state import CHOSEN_RGB, PATH_Z, PlanView, missing_labels
from app.worker import Ticket
from navwm.eval import planner as planning
from navwm.eval.metrics import ate
from navwm.explore import Decision, Settings, decide, encode_decision
from navwm.geometry import future_waypoints, to_world

FLOW_STEPS = (1, 32)
SEED = (0, 2**31 - 1)
VIEW_SIZES = {"small": 360, "large": 720, "huge": 1080}  # first-person view panel widths, pixels


def planner_options(caps) -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """(policies, scorers, default scorer) the checkpoint supports (`caps`: app.resources.Capabilities,
    None without a checkpoint: everything is listed and planning says why it cannot run). The default is
    the shipped planner's `foresight` where the checkpoint carries its critic and weights (the scorer the
    report's rollouts use), else the paper's `latent_intent`."""
    policies, scorers = tuple(planning.POLICIES), tuple(planning.SCORERS)
    if caps is not None:
        if not getattr(caps, "goal_head", False):  # the goal scorer steers by the goal head's estimate
            scorers = tuple(sc for sc in scorers if sc != "goal")
        if not caps.world_model:  # nothing can be imagined: the proposals ranked by their own probabilities
            policies = tuple(p for p in policies if p != "cem")
            scorers = ("intent",)
        if not caps.proposals:  # no candidates to rank: only CEM's sampled action sequences
            policies = tuple(p for p in policies if p == "cem")
            scorers = tuple(sc for sc in scorers if sc in planning.CEM_SCORERS)
        if not policies or not scorers:
            return ("unavailable",), ("unavailable",), "unavailable"
    if caps is not None and getattr(caps, "foresight", False) and "foresight" in scorers:
        return policies, scorers, "foresight"
    return policies, scorers, planning.DEFAULT_SCORER if planning.DEFAULT_SCORER in scorers else scorers[0]


def _same_image(a, b) -> bool:
    return a is b or (a is not None and b is not None and a.shape == b.shape and np.array_equal(a, b))


class PlanPanel:
    def __init__(self, s, tabs):
        self.s = s
        gui = s.client.gui
        cb = s._callback
        self.plan_count = 0
        self.encodes = 0  # observation + goal VAE encodes run (tests: one per selection, not one per plan)
        # encode_decision of the last (checkpoint entry, observation, goal image): only the model worker
        # reads or writes it, so it needs no lock.
        self._encoded: tuple | None = None
        self.last_plan_ms: dict[str, float] = {}
        k = s.num_candidates()
        self.top_k = (1, k)
        with tabs.add_tab("Plan", viser.Icon.ROUTE):
            with gui.add_folder("Foresight planner"):
                self.policy_dd = gui.add_dropdown("Planner", ("foresight",))
                self.scorer_dd = gui.add_dropdown("Scorer", ("latent",))
                self.k_slider = gui.add_slider("Candidates (top-K)", 1, max(k, 2), 1, k)
                self.steps_slider = gui.add_slider("Flow steps", *FLOW_STEPS, 1, 8)
                self.seed_num = gui.add_number("Sampling seed", 0, min=SEED[0], max=SEED[1], step=1)
                for h in (self.k_slider, self.steps_slider, self.seed_num, self.policy_dd, self.scorer_dd):
                    h.on_update(cb("replan", self.maybe_replan))
                self.frustums_cb = gui.add_checkbox("Imagined frames in 3D", True)
                self.frustums_cb.on_update(cb("redraw", self._redraw))
                self.auto_cb = gui.add_checkbox("Re-plan on change", True)
                self.auto_cb.on_update(cb("auto", lambda: s._flag(self.auto_cb)))
                self.plan_btn = gui.add_button("Plan", icon=viser.Icon.PLAYER_PLAY, color="green")
                self.plan_btn.on_click(lambda _: self.clicked())
                self.latency_md = gui.add_markdown("_no plan yet_")
                self.legend_html = gui.add_html("")
                self.chart = gui.add_plotly(views.score_figure(None, np.zeros(1), None, ""), aspect=1.6)
                self.why_md = gui.add_markdown("")
                self.foresight_img = gui.add_image(views.blank_tile(text="plan first"), label="imagined t+1..t+N of every candidate")
            with gui.add_folder("Candidate"):
                self.cand_slider = gui.add_slider("Candidate", 0, max(k - 1, 1), 1, 0)
                self.cand_slider.on_update(cb("candidate", self._on_candidate))
                self.cand_md = gui.add_markdown("")
                self.cand_img = gui.add_image(views.blank_tile(text="plan first"), label="imagined / predicted vs real")
                self.legend = gui.add_html(views.semantic_legend_html())
        plan_cmd = gui.add_command("Plan", hotkey="P", description="re-plan from the current observation")
        plan_cmd.on_trigger(lambda _: self.clicked())
        s.commands["plan"] = plan_cmd
        # The large first-person view: a panel of its own the user can widen (VIEW_SIZES).
        self.view_panel = gui.add_panel()
        with self.view_panel.add_tab("First-person view", viser.Icon.CAMERA):
            self.view_size = gui.add_button_group("Size", tuple(VIEW_SIZES))
            self.view_size.on_click(lambda e: s._later("view-size", lambda v=e.target.value: self._on_view_size(v)))
            self.view_step = gui.add_slider("Future step", 1, 8, 1, 1)
            self.view_step.on_update(cb("view-step", self._draw_view))
            self.view_img = gui.add_image(views.blank_tile(text="plan first"), label="observation + paths | imagined | scene at that pose")
        self.view_width = VIEW_SIZES["small"]
        self.view_panel.dock_left()
        self.view_panel.set_width(self.view_width)

    # ------------------------------------------------------------------ checkpoint
    def apply_model(self, caps) -> None:
        """Offer what the tab's checkpoint can do; size the K controls and the Euler steps from it."""
        s = self.s
        policies, scorers, default = planner_options(caps)
        s._set(self.policy_dd, options=policies, value=policies[0])
        s._set(self.scorer_dd, options=scorers, value=default)
        k = s.num_candidates()
        self.top_k = (1, k)
        s._set(self.k_slider, max=max(k, 2), value=k)
        s._set(self.cand_slider, max=max(k - 1, 1), value=0)
        try:
            steps = int(s.model.predictor().cfg.world_model.sample_steps)  # what evaluation uses
            n = int(s.model.predictor().cfg.frames.horizon)
        except Exception:  # no usable model: the page already says why
            steps, n = 8, 8
        s._set(self.steps_slider, value=min(max(steps, FLOW_STEPS[0]), FLOW_STEPS[1]))
        s._set(self.view_step, max=max(n, 2), value=1)
        wm = caps is not None and caps.world_model
        self.steps_slider.disabled = not wm
        self.frustums_cb.disabled = not wm
        self.scorer_dd.disabled = len(scorers) == 1
        self.plan_btn.disabled = policies == ("unavailable",)
        s.commands["plan"].disabled = policies == ("unavailable",)

    def settings(self) -> Settings:
        s = self.s
        policy, scorer = s._pick(self.policy_dd), s._pick(self.scorer_dd)
        if policy == "unavailable":
            raise ValueError("no planner can run on this checkpoint (see the notice at the top)")
        return Settings(policy=policy, scorer=scorer, top_k=s._int(self.k_slider, *self.top_k), steps=s._int(self.steps_slider, *FLOW_STEPS),
                        seed=s._int(self.seed_num, *SEED))  # fmt: skip

    # ------------------------------------------------------------------ requests
    def clicked(self) -> None:
        t_click = time.perf_counter()  # the latency shown counts from the click, not from the queue
        self.s._later("plan-request", lambda: self.request(t_click, force=True))

    def maybe_replan(self) -> None:
        s = self.s
        if s.model.error is not None or tuple(self.policy_dd.options) == ("unavailable",):
            return
        self.settings()  # every change is checked as it comes in: a refused value goes back at once, re-planned or not
        if s._flag(self.auto_cb) and s.obs is not None:
            self.request(time.perf_counter())
        else:
            self.prepare()

    def prepare(self) -> Ticket | None:
        """Encode the current observation and goal ahead of the next click (a job on the model worker;
        a newer selection supersedes it). Nothing is said when it fails: the plan reports the error."""
        s = self.s
        with s.lock:
            obs, goal, entry = s.obs, s.goal, s.model
        if obs is None or entry.error is not None:
            return None
        image = goal.image if goal is not None else None

        def job(ticket: Ticket) -> None:
            if not s.res.model_lock.acquire(abandon=lambda: not s.worker.is_current(ticket)):
                return
            try:
                if s.worker.is_current(ticket):
                    with torch_threads(self.threads):
                        self.encoding(entry, obs, image)
            except Exception:  # the same encode runs again in the plan, which says what is wrong
                pass
            finally:
                s.res.model_lock.release()

        return s.worker.submit("encode", job)

    @property
    def threads(self) -> int | None:
        """torch threads of a plan's networks (None: the app's)."""
        return getattr(self.s.app.config, "plan_threads", 0) or None

    def encoding(self, entry, obs, goal_image):
        """`encode_decision` of (observation, goal image) on `entry`'s predictor, computed once per
        selection (model worker, model lock held)."""
        e = self._encoded
        if e is not None and e[0] is entry and e[1] is obs and _same_image(e[2], goal_image):
            return e[3]
        value = encode_decision(entry.predictor(), obs.context, obs.obs, goal_image)
        self.encodes += 1
        self._encoded = (entry, obs, goal_image, value)
        return value

    def request(self, t_click: float, force: bool = False) -> Ticket | None:
        """Submit a plan for the current observation and goal (runs on the model worker; newer supersedes)."""
        s = self.s
        with s.lock:
            if s.obs is None:
                s.say("select an observation first", "warn")
                return None
            if s.model.error is not None:
                s.say(f"cannot plan: {s.model.error}", "error")
                return None
            caps = s.model.capabilities()
            if not caps.proposals and (not caps.world_model or s.goal is None or s.goal.image is None):
                s.say("cannot plan: this checkpoint has no trajectory head" + (", and CEM needs a goal image" if caps.world_model
                      else " and no world model"), "warn" if force else "info")  # fmt: skip
                return None
            obs, goal, settings, entry = s.obs, s.goal, self.settings(), s.model
        return s.worker.submit("plan", lambda ticket: self._job(ticket, t_click, obs, goal, settings, entry))

    def _job(self, ticket: Ticket, t_click: float, obs, goal, settings: Settings, entry) -> None:
        s = self.s
        caps = entry.capabilities()
        what = (f"imagining the candidates ({settings.steps} flow steps)" if caps.world_model else "ranking the proposals by intent (no world model)")
        note = s.client.add_notification("Planning", f"{settings.policy}: {what}…", loading=True, with_close_button=False)
        try:
            t0 = time.perf_counter()
            superseded = lambda: not s.worker.is_current(ticket)  # noqa: E731
            # Wait in line for the shared model (FIFO over all tabs), leave the line when superseded,
            # and stop between two network calls when a newer plan of this tab comes in.
            if not s.res.model_lock.acquire(abandon=superseded):
                return
            shown_first: dict = {}
            image = goal.image if goal is not None else None
            try:
                if superseded():
                    return
                with cancellable(superseded), torch_threads(self.threads) as threads:
                    shown_first["threads"] = threads
                    t_enc, n_enc = time.perf_counter(), self.encodes
                    enc = self.encoding(entry, obs, image)
                    shown_first["encode"] = 1e3 * (time.perf_counter() - t_enc) if self.encodes > n_enc else 0.0  # 0: encoded when selected
                    if superseded():
                        return
                    d = decide(entry.predictor(), obs.context, obs.obs, image, settings, obs.spacing, encoded=enc, late_reasoning=True,
                               on_chosen=lambda d: self._show_first(d, obs, goal, ticket, t_click, shown_first))  # fmt: skip
            finally:
                s.res.model_lock.release()
            if not s.worker.is_current(ticket):
                return
            view = PlanView.of(d, obs, goal, str(entry.checkpoint))
            # What the real scene shows at every candidate pose, rendered beside the drawing of the
            # candidates (after the networks, which had both cores).
            render = Background(lambda: self._render_scene(view)) if obs.world is not None and view.planner != "cem" else None
            with s.lock:
                s.plan = view
                if "chosen_sent" not in shown_first:
                    self._set_candidate(view)
                self.draw(view)
                if render is not None:
                    view.sim_frames = render.result()
                self.show_candidate()
                s.client.flush()
                t3 = time.perf_counter()
                view.timings.update(queue=1e3 * (t0 - t_click), compute=1e3 * (t3 - t0), sent=1e3 * (t3 - t_click), **shown_first)
                self.last_plan_ms = dict(view.timings)
                self.plan_count += 1
                self._latency(view)
        finally:
            note.remove()

    def _set_candidate(self, view: PlanView) -> None:
        first = view.chosen if view.chosen is not None else int(np.argmax(view.rank_key))
        self.s._set(self.cand_slider, max=max(len(view.candidates) - 1, 1), value=first)

    @staticmethod
    def _render_scene(view: PlanView) -> np.ndarray:
        """(C, N, H, W, 3) what the scene shows at every candidate pose."""
        c, n = view.candidates.shape[:2]
        poses = np.concatenate([view.world_xy.reshape(-1, 2), view.world_yaw.reshape(-1, 1)], axis=1)
        sim = view.obs.world.renderer.render(poses, intrinsics_of(view.obs.traj)).rgb
        return sim.reshape(c, n, *sim.shape[1:])

    def _show_first(self, d: Decision, obs, goal, ticket: Ticket, t_click: float, out: dict) -> None:
        """The chosen candidate, decoded before the others: its path, frustums and the first-person view."""
        s = self.s
        if not s.worker.is_current(ticket):
            return
        view = PlanView.of(d, obs, goal)
        with s.lock:
            s.plan = view
            self._set_candidate(view)
            scene = s.client.scene
            scene.remove_by_name("/plan")
            self._draw_candidate(view, d.first, CHOSEN_RGB if d.chosen is not None else (255, 255, 255), True)
            self._draw_view()
            s.client.flush()
        out["chosen_sent"] = 1e3 * (time.perf_counter() - t_click)

    def _latency(self, view: PlanView) -> None:
        t = view.timings
        frames = 0 if view.frames is None else int(np.prod(view.frames.shape[:2]))
        if not frames:
            self.latency_md.content = (f"**{t['sent']:.0f} ms** click → plan sent · nothing imagined "
                                       f"({view.planner} on the '{view.scorer or 'intent'}' scorer, no world model)")  # fmt: skip
            return
        first = f"**{t['chosen_sent']:.0f} ms** click → chosen candidate's frames sent · " if "chosen_sent" in t else ""
        model = " · ".join(f"{k} {t[k]:.0f}" for k in ("encode", "propose", "reason", "imagine", "score", "decode_chosen", "imagine_rest", "decode_rest", "cem") if k in t)
        if t.get("encode") == 0.0:
            model += " (observation encoded when selected)"
        if "threads" in t:
            model += f" · {t['threads']:.0f} torch thread{'s' if t['threads'] != 1 else ''}"
        self.latency_md.content = f"{first}**{t['sent']:.0f} ms** → all {frames} imagined frames sent · model ms: {model}"

    # ------------------------------------------------------------------ drawing
    def _redraw(self) -> None:
        if self.s.plan is not None:
            self.draw(self.s.plan)

    def shown(self, view: PlanView) -> list[int]:
        """Candidates drawn: the top-K by score (CEM) or intent probability, plus the planner's choice."""
        order = list(np.argsort(-np.asarray(view.rank_key), kind="stable"))
        keep = order[: self.s._int(self.k_slider, *self.top_k, fix=False)]
        if view.chosen is not None and view.chosen not in keep:
            keep.append(view.chosen)
        return [int(i) for i in keep]

    def colors(self, view: PlanView) -> dict[int, tuple]:
        c = views.intent_colors(view.probs if view.probs is not None else np.exp(np.clip(view.rank_key - view.rank_key.max(), -30, 0)))
        return {k: CHOSEN_RGB if k == view.chosen else tuple(int(v) for v in c[k]) for k in range(len(view.candidates))}

    def _draw_candidate(self, view: PlanView, k: int, col, label: bool, scene=None) -> None:
        s, o = self.s, view.obs
        scene = scene or s.client.scene
        chosen = k == view.chosen
        pts = np.concatenate([o.pose[None, :2], view.world_xy[k]], axis=0)  # (N+1, 2)
        pts3 = np.concatenate([pts, np.full((len(pts), 1), PATH_Z + 0.01 * chosen)], axis=1)
        scene.add_spline_catmull_rom(f"/plan/cand_{k}", pts3, color=col, thickness=0.09 if chosen else 0.04)
        # A clickable knob at the candidate's end (viser splines take no clicks, spheres and frustums
        # do; viser 1.1 has no hover events): a click selects the candidate, and its label moves there.
        knob = scene.add_icosphere(f"/plan/end_{k}", radius=0.08 if chosen else 0.06, color=col, position=tuple(pts3[-1]))
        if scene is s.client.scene:
            knob.on_click(self._clicked_candidate(k))
        if label:
            scene.add_label(f"/plan/label_{k}", view.label(k), position=tuple(pts3[-1] + [0, 0, 0.25]))
        if s._flag(self.frustums_cb) and view.frames is not None and (view.ready is None or view.ready[k]):
            k_int = intrinsics_of(o.traj)
            f, n = view.frames.shape[1], view.world_xy.shape[1]
            for j in range(f):
                jj = j if f == n else n - 1  # CEM: end frames only
                x, y = view.world_xy[k, jj]
                fr = scene.add_camera_frustum(f"/plan/imagined/c{k}_{j}", fov=np.deg2rad(k_int.vfov_deg), aspect=k_int.width / k_int.height,
                                              scale=0.18, image=view.frames[k, j], color=col, wxyz=views.camera_wxyz(view.world_yaw[k, jj]),
                                              position=(x, y, s.camera_height(o)))  # fmt: skip
                if scene is s.client.scene:
                    fr.on_click(self._clicked_candidate(k))

    def _clicked_candidate(self, k: int):
        """The click callback of candidate `k`'s knob and frustums (queued on the tab's ui thread)."""
        return lambda _event: self.s._later("candidate", lambda: self.pick(k))

    def pick(self, k: int) -> None:
        """Select candidate `k` (a click in 3D): the slider, its label, the inspector and the large view follow."""
        view = self.s.plan
        if view is None or not 0 <= k < len(view.candidates):
            return  # a click on a knob of a plan that has been replaced meanwhile
        self.s._set(self.cand_slider, value=int(k))
        self._on_candidate()

    def selected(self, view: PlanView) -> int:
        return self.s._int(self.cand_slider, 0, len(view.candidates) - 1, fix=False)

    def draw(self, view: PlanView) -> None:
        s, o = self.s, view.obs
        scene = s.client.scene
        shown, cols = self.shown(view), self.colors(view)
        sel = self.selected(view)
        scene.remove_by_name("/plan")
        scene.add_frame("/plan", show_axes=False)
        for k in shown:
            self._draw_candidate(view, k, cols[k], label=k in (view.chosen, sel))
        # Anchor codebook: the K anchor targets (spacing units, robot frame) as points in the world
        # (only the anchor head has one; gmm / diffusion / regression baselines draw none).
        if view.anchors is not None:
            a_xy, _ = to_world(view.anchors * o.spacing, np.zeros(len(view.anchors)), o.pose[:2], float(o.pose[2]))
            scene.add_point_cloud("/plan/anchors", np.concatenate([a_xy, np.full((len(a_xy), 1), PATH_Z)], 1).astype(np.float32),
                                  colors=(240, 240, 240), point_size=0.12, point_shape="diamond")  # fmt: skip
        self.legend_html.content = views.candidate_legend_html([(cols[k], view.label(k), k in (view.chosen, sel)) for k in shown])
        # Every shown candidate's imagined frames go to the page as one image (rows ordered as ranked).
        if view.frames is not None:
            if view.frames.shape[1] == 1:  # CEM end frames: 8 per row
                tiles = [view.frames[k, 0] for k in shown]
                rows = [tiles[i : i + 8] for i in range(0, len(tiles), 8)]
                labels = [view.label(shown[i]) for i in range(0, len(tiles), 8)]
            else:
                rows = [list(view.frames[k]) for k in shown]
                labels = [view.label(k) for k in shown]
            self.foresight_img.image = views.grid(rows, labels, size=64)
        else:
            self.foresight_img.image = views.blank_tile(text="no world model")
        probs = view.probs if view.probs is not None else np.zeros(len(view.candidates))
        self.chart.figure = views.score_figure(view.scores, probs, view.chosen, view.scorer)
        chosen = f"**chosen: c{view.chosen}** ({view.planner})" if view.chosen is not None else "**no planner choice**"
        self.why_md.content = f"{chosen} · scorer: `{view.scorer or 'n/a'}`\n\n{view.explanation}"

    def _on_candidate(self) -> None:
        if self.s.plan is not None:
            self.draw(self.s.plan)  # the selected candidate's label moves with it
            self.show_candidate()

    def _on_view_size(self, size) -> None:
        from app.validate import choice

        self.view_width = VIEW_SIZES[choice(size, tuple(VIEW_SIZES), "Size")]
        self.view_panel.set_width(self.view_width)
        self._draw_view()

    # ------------------------------------------------------------------ the first-person view
    def view_image(self, view: PlanView, k: int, j: int, width: int) -> np.ndarray:
        """The first-person view of candidate `k` at future step `j` (1..N): observation with every
        shown candidate's path projected | imagined | scene (or recording) at that pose; below, the
        warp prior and predicted depth / semantics, each tile upscaled nearest to width / 3."""
        o = view.obs
        n = view.candidates.shape[1]
        j = min(max(j, 1), n)
        intr = intrinsics_of(o.traj)
        h_cam = self.s.camera_height(o)
        cols = self.colors(view)
        size = o.obs.shape[0]
        f = max(1, width // (3 * size))
        big = views.upscale(o.obs, f)
        paths, colors, thick = [], [], []
        sx, sy = o.obs.shape[1] / intr.width, o.obs.shape[0] / intr.height
        for c in self.shown(view):
            pts = np.concatenate([[[0.0, 0.0]], view.candidates[c, :, :2] * o.spacing])  # (N+1, 2) metres, robot frame
            px = views.project_ground(pts, intr, h_cam) * np.array([sx, sy]) * f
            paths.append(px)
            colors.append((255, 255, 255) if c == k and c != view.chosen else cols[c])
            thick.append(max(2, f) if c in (k, view.chosen) else max(1, f // 2))
        tiles = [views.draw_paths(big, paths, colors, thick)]
        blank = views.blank_tile(size, "n/a")
        imag = view.frames[k, min(j - 1, view.frames.shape[1] - 1)] if view.frames is not None and (view.ready is None or view.ready[k]) else blank
        tiles.append(views.upscale(views.as_tile(imag, size), f))
        tr, t = o.traj, o.t
        if view.sim_frames is not None:  # the scene rendered at the candidate's pose
            real = view.sim_frames[k, j - 1]
        elif t + j < len(tr):  # no scene to render the candidate's pose: the recording j steps on
            real = self.s.res.frame(tr.frames[t + j])
        else:
            real = blank
        tiles.append(views.upscale(views.as_tile(real, size), f))
        low = []
        if view.prior_frames is not None and (view.ready is None or view.ready[k]):
            low.append(views.mark_holes(view.prior_frames[k, j - 1 : j], view.prior_visible[k, j - 1 : j])[0])
        if view.depth is not None:
            low.append(views.colorize_depth(view.depth[k, j - 1]))
        if view.semantic is not None and view.semantic.ndim == 4:
            low.append(views.colorize_semantic(view.semantic[k, j - 1]))
        low = [views.upscale(views.as_tile(x, size), f) for x in low]
        while low and len(low) < 3:
            low.append(np.full_like(low[0], 255))
        rows = [np.concatenate(tiles, 1)] + ([np.concatenate(low, 1)] if low else [])
        return np.concatenate(rows, 0)

    def _draw_view(self) -> None:
        view = self.s.plan
        if view is None:
            return
        k = self.selected(view)
        j = self.s._int(self.view_step, 1, view.candidates.shape[1], fix=False)
        self.view_img.image = self.view_image(view, k, j, self.view_width)

    def show_candidate(self) -> None:
        s = self.s
        view = s.plan
        o = view.obs
        k = self.selected(view)
        n = view.candidates.shape[1]
        tr, t = o.traj, o.t
        res = s.res
        have_future = t + n < len(tr)
        rows, labels = [], []
        if view.frames is not None:
            rows.append(list(view.frames[k]))
            labels.append(f"imagined c{k}")
        if view.unrefined_frames is not None and k < len(view.unrefined_frames):
            # The same frames before the frame refiner (navwm.model.frame_refiner): what it sharpened, and
            # where it drew texture of its own.
            rows.append(list(view.unrefined_frames[k]))
            labels.append("before the frame refiner")
        if view.prior_frames is not None and k < len(view.prior_frames):
            # What the geometry alone gives (the current frame moved by the predicted depth), its holes
            # in magenta: the difference to the row above is what the world model added.
            rows.append(list(views.mark_holes(view.prior_frames[k], view.prior_visible[k])))
            labels.append("depth warp (holes)")
        real_depth = real_sem = real_feat = None
        if have_future:
            rows.append([res.frame(tr.frames[t + j]) for j in range(1, n + 1)])
            labels.append("recorded t+1..")
            if tr.depth is not None:
                real_depth = [res.depth(tr.depth[t + j]) for j in range(1, n + 1)]
            if tr.semantic is not None:
                real_sem = [res.semantic(tr.semantic[t + j]) for j in range(1, n + 1)]
            if tr.semantic_features is not None:  # navwm-label's SAM features (real robot data)
                real_feat = np.stack([res.semantic_features(tr.semantic_features[t + j]) for j in range(1, n + 1)])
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
            rows.append([views.colorize_semantic(x) for x in sem])
            labels.append("pred semantics")
        if real_sem is not None:
            rows.append([views.colorize_semantic(x) for x in real_sem])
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
        label = view.label(k).replace("*", "\\*")  # the chosen one's "* " marker is not markdown emphasis
        lines = [f"**{label}**" + (" · **chosen by the planner**" if k == view.chosen else "")]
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
            present = None if sem is None else np.concatenate([sem.ravel(), *(x.ravel() for x in (real_sem or []))])
            self.legend.content = views.semantic_legend_html(present)
        pts = np.concatenate([o.pose[None, :2], view.world_xy[k]], 0)
        s.client.scene.add_spline_catmull_rom("/plan/inspected", np.concatenate([pts, np.full((len(pts), 1), PATH_Z + 0.02)], 1),
                                              color=(255, 255, 255), thickness=0.025)  # fmt: skip
        self._draw_view()
