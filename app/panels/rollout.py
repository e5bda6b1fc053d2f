"""The Rollout tab (issue 6 stories 6, 9; issue 16 item 4): rollouts as recordings.

Every step of a rollout (imagined, closed loop, replay) is recorded: the pose, the frame the agent
saw, who was in control, and the decision (all candidates in the world, scores, the chosen one, its
imagined frames, the explanation). The timeline slider scrubs any recorded step; stepping on from a
scrubbed step continues from the live end. Control switches between the policy and the user in the
middle of a rollout (`navwm.eval.rollout.user_step`: the user's waypoint is rendered from the scene in
closed loop, imagined by the world model in an imagined rollout), and between imagination and
reality at the same pose ("Views from", `navwm.eval.rollout.switch_mode`: the world model imagines
the next views, or the scene renders them; the pose, path and metrics go on). Exports: GIF / MP4 + JSON, and a
standalone HTML page of the recording through viser's own scene serialization (app/export.py).
"""

from __future__ import annotations

import time

import numpy as np
import viser

from app import backends, views
from app.export import standalone_page
from app.state import CHOSEN_RGB, PATH_Z, ROBOT_RGB, Observation
from app.worker import Ticket
from navwm.eval import planner as planning
from navwm.eval import rollout as ro
from navwm.eval.memory import MemoryConfig
from navwm.geometry import to_world

ROLLOUT_MODES = {"imagined (paper)": "imagined", "closed loop (simulator)": "closed_loop", "dataset replay": "replay"}
CONTROLS = ("policy", "user")
# What the foresight planner remembers between decisions (navwm.eval.memory), by the menu's name.
MEMORY = {"off": "", "contacts (bumps + escape turn: the chosen memory, navwm.eval.planner.CHOSEN_MEMORY)": planning.CHOSEN_MEMORY,
          "contacts + goal tracking": "goal,bumps,escape", "contacts + map (route round what was seen)": "map,bumps,escape"}
# How the foresight planner approaches the goal (navwm.eval.planner.CHOSEN_LOOP), by the menu's name: the report's
# NavWM rows run with the chosen settings.
APPROACH = {"chosen (near-goal mode, goal verifier, arc to the goal)": True, "plain (the proposals alone)": False}
VIEWS = {"imagination": "imagined", "reality": "closed_loop"}  # "Views from" -> the rollout mode that makes them
USER_ACTIONS = {"forward": (1.0, 0.0, 0.0), "left": (0.6, 0.0, 0.35), "right": (0.6, 0.0, -0.35)}
EXECUTE = (1, 8)


class RolloutPanel:
    def __init__(self, s, tabs):
        self.s = s
        gui = s.client.gui
        cb = s._callback
        self.rollout = None  # navwm.eval.rollout.RolloutState
        self.rollout_log: list[dict] = []  # the recording, one record per step
        self.playing = False
        with tabs.add_tab("Rollout", viser.Icon.PLAYER_TRACK_NEXT):
            self.ro_mode = gui.add_dropdown("Mode", tuple(ROLLOUT_MODES), initial_value="imagined (paper)")
            self.ro_mode.on_update(cb("rollout-reset", lambda: self.request("reset")))
            self.ro_execute = gui.add_slider("Waypoints per decision", *EXECUTE, 1, 1)
            self.ro_memory = gui.add_dropdown("Memory", tuple(MEMORY), initial_value="off",
                                              hint="foresight only: remember where the robot touched something (and turn away when every candidate is blocked), and fuse the goal estimate over the rollout")  # fmt: skip
            self.ro_memory.on_update(cb("rollout-reset", lambda: self.request("reset")))
            self.ro_approach = gui.add_dropdown("Approach", tuple(APPROACH), initial_value=tuple(APPROACH)[0],
                                                hint=f"foresight only: within {planning.CHOSEN_LOOP['near_goal']:g} m of the goal estimate drop the intent term, read a near goal with the goal verifier, and within {planning.CHOSEN_LOOP['seek_goal']:g} m let an arc through the goal compete (the report's settings)")  # fmt: skip
            self.ro_approach.on_update(cb("rollout-reset", lambda: self.request("reset")))
            self.control_dd = gui.add_dropdown("Control", CONTROLS, initial_value="policy")
            self.control_dd.on_update(cb("control", self._on_control))
            self.views_dd = gui.add_dropdown("Views from", tuple(VIEWS), initial_value="imagination",
                                             hint="switch mid-rollout, at the same pose: the world model imagines the next views, or the scene renders them")  # fmt: skip
            self.views_dd.on_update(cb("views", self._on_views))
            self.ro_step_btn = gui.add_button("Step", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.ro_step_btn.on_click(cb("rollout-step", lambda: self.request("step")))
            self.ro_play_btn = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.ro_play_btn.on_click(cb("rollout-step", lambda: self.request("play")))
            self.ro_pause_btn = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.ro_pause_btn.on_click(lambda _: self.request("pause"))  # only clears a flag: at once
            self.ro_reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.ro_reset_btn.on_click(cb("rollout-reset", lambda: self.request("reset")))
            self.user_btns = {}
            for name in USER_ACTIONS:
                self.user_btns[name] = gui.add_button(f"user: {name}", visible=False)
                self.user_btns[name].on_click(cb("rollout-user", lambda n=name: self.request_user(n)))
            self.timeline = gui.add_slider("Recorded step", 0, 1, 1, 0, disabled=True)
            self.timeline.on_update(cb("timeline", self._on_timeline))
            self.ro_md = gui.add_markdown("_no rollout_")
            self.ro_img = gui.add_image(views.blank_tile(text="no rollout"), label="rollout observation")
            with gui.add_folder("Export"):
                self.export_gif = gui.add_button("Export GIF + JSON", icon=viser.Icon.DOWNLOAD)
                self.export_gif.on_click(cb("export", lambda: self.export("gif")))
                self.export_mp4 = gui.add_button("Export MP4 + JSON", icon=viser.Icon.DOWNLOAD)
                self.export_mp4.on_click(cb("export", lambda: self.export("mp4")))
                self.export_page_btn = gui.add_button("Export standalone page", icon=viser.Icon.WORLD)
                self.export_page_btn.on_click(cb("export", self.export_page))

    # ------------------------------------------------------------------ availability
    def modes(self, o: Observation) -> tuple[str, ...]:
        """Rollout modes offered for observation `o` (labels of ROLLOUT_MODES)."""
        caps = self.s.model.capabilities()
        out = []
        for label, mode in ROLLOUT_MODES.items():
            if mode == "closed_loop" and o.world is None:
                continue  # the next view is rendered from the scene: real robot data has none
            if mode == "imagined" and caps is not None and not caps.world_model:
                continue  # the next view is imagined by the world model
            if mode == "closed_loop" and caps is not None and not (caps.proposals or caps.world_model):
                continue
            out.append(label)
        return tuple(out)

    def apply_observation(self, o: Observation) -> None:
        s = self.s
        s._set(self.ro_mode, options=self.modes(o))
        # Both kinds of views need the scene (reality) and a world model (imagination).
        both = all(label in self.modes(o) for label in ("imagined (paper)", "closed loop (simulator)"))
        self.views_dd.disabled = not both
        self._sync_views()

    def _sync_views(self) -> None:
        """"Views from" shows where the live rollout's (else the chosen mode's) next views come from."""
        s = self.s
        label = self.ro_mode.value
        mode = self.rollout.config.mode if self.rollout is not None else ROLLOUT_MODES.get(label) if isinstance(label, str) else None
        views = {m: v for v, m in VIEWS.items()}.get(mode)
        if views is not None:
            s._set(self.views_dd, value=views)

    def apply_model(self, caps) -> None:
        if self.s.obs is not None:
            self.apply_observation(self.s.obs)

    # ------------------------------------------------------------------ requests
    def request(self, command: str) -> Ticket | None:
        """step / play / pause / reset of a rollout through `navwm.eval.rollout` (runs on the worker)."""
        s = self.s
        if command == "pause":
            self.playing = False
            return None
        if command == "reset":
            with s.lock:
                self.reset()
            return None
        if command not in ("step", "play"):
            s.say(f"unknown rollout command {command!r}", "error")
            return None
        with s.lock:
            label = s._pick(self.ro_mode, tuple(ROLLOUT_MODES))
            mode = ROLLOUT_MODES[label]
            if mode != "replay" and s.model.error is not None:
                s.say(f"cannot roll out: {s.model.error}", "error")
                return None
            if s.obs is not None and label not in self.modes(s.obs):
                why = ("it renders each new view from the 3D scene and this trajectory has none (real robot data)" if mode == "closed_loop"
                       else "this checkpoint cannot serve it (see the notice at the top)")  # fmt: skip
                s.say(f"no {label} rollout here: {why}", "warn")
                return None
            if s._pick(self.control_dd, CONTROLS) == "user":
                s.say("the user is in control: use the 'user:' buttons, or switch Control back to policy", "warn")
                return None
        self.playing = command == "play"
        return s.worker.submit("rollout", lambda ticket: self._job(ticket))

    def request_user(self, action: str) -> Ticket | None:
        s = self.s
        if action not in USER_ACTIONS:
            raise ValueError(f"unknown user action {action!r}")
        if s._pick(self.control_dd, CONTROLS) != "user":
            raise ValueError("switch Control to user first")
        return s.worker.submit("rollout", lambda ticket: self._job(ticket, USER_ACTIONS[action]))

    def _on_control(self) -> None:
        user = self.s._pick(self.control_dd, CONTROLS) == "user"
        if user:
            self.playing = False  # the policy stops where it is; the user drives on from there
        for b in self.user_btns.values():
            b.visible = user
        self.s.say(f"rollout control: {'user (the user: buttons move the robot one waypoint)' if user else 'policy'}")

    def _on_views(self) -> None:
        """Switch the live rollout between imagination and reality at its current pose (on the model
        worker, after a step in flight); without one, choose the mode the next rollout starts in."""
        s = self.s
        mode = VIEWS[s._pick(self.views_dd, tuple(VIEWS))]
        st = self.rollout
        if st is None or st.done:
            label = {m: lab for lab, m in ROLLOUT_MODES.items()}[mode]
            if s.obs is not None and label not in self.modes(s.obs):
                self._sync_views()
                raise ValueError(f"no {label} rollout here: " + ("this trajectory has no 3D scene (real robot data)" if mode == "closed_loop"
                                                                 else "this checkpoint has no world model"))  # fmt: skip
            s._set(self.ro_mode, value=label)
            self.reset()
            return
        if st.config.mode == mode:
            return
        resume = self.playing
        s.worker.submit("rollout", lambda ticket: self._switch(ticket, st, mode, resume))

    def _switch(self, ticket: Ticket, st, mode: str, resume: bool) -> None:
        s = self.s
        before = st.history[-1]
        with s.res.model_lock:
            ro.switch_mode(st, mode)
        if not s.worker.is_current(ticket) or st is not self.rollout:
            return
        with s.lock:
            label = {m: lab for lab, m in ROLLOUT_MODES.items()}[mode]
            s._set(self.ro_mode, value=label)  # the live mode, without a reset
            self._sync_views()
            if mode == "closed_loop":  # what the agent imagined here, and what is really there
                self.ro_img.image = views.grid([[before, st.history[-1]]], [f"step {st.steps}: imagined | real at the same pose"])
            s.say(f"rollout: views from {'reality (the scene renders them)' if mode == 'closed_loop' else 'imagination (the world model)'} "
                  f"from step {st.steps} on, at the same pose")  # fmt: skip
        if resume:
            self.playing = True
            self._job(ticket)

    def reset(self) -> None:
        s = self.s
        self.playing = False
        s.worker.cancel("rollout")
        self.rollout, self.rollout_log = None, []
        s.client.scene.remove_by_name("/rollout")
        s._set(self.timeline, max=1, value=0)
        self.timeline.disabled = True
        self._sync_views()
        self.ro_md.content = "_no rollout: Step or Play starts one from the chosen observation toward the goal_"

    def _start(self):
        s = self.s
        mode = ROLLOUT_MODES[s._pick(self.ro_mode, self.modes(s.obs))]
        st = s.tabs.plan.settings()
        data = backends.episode_from_selection(s.obs, s.goal, mode)  # ValueError says why not
        predictor = None if mode == "replay" else s.model.predictor()
        planner = planning.PlannerConfig(scorer=st.scorer, top_k=st.top_k, steps=st.steps, seed=st.seed)
        if APPROACH[s._pick(self.ro_approach, tuple(APPROACH))]:
            planner = planning.chosen_loop(planner, predictor)  # without a goal verifier, the rest of the settings
        cfg = ro.RolloutConfig(
            mode=mode, policy=st.policy, execute=s._int(self.ro_execute, *EXECUTE), seed=st.seed,
            planner=planner,
            cem=planning.CEMConfig(scorer=st.cem_scorer, steps=st.steps, seed=st.seed),
            memory=MemoryConfig.from_parts(MEMORY[s._pick(self.ro_memory, tuple(MEMORY))]),
        )  # fmt: skip
        return ro.start_rollout(data, predictor, cfg)

    def _job(self, ticket: Ticket, user_action=None) -> None:
        s = self.s
        with s.lock:
            if s.obs is None:
                return
            if self.rollout is None or self.rollout.done and not self.rollout_log:
                self.rollout, self.rollout_log = self._start(), []
                s.client.scene.remove_by_name("/rollout")
            st, o = self.rollout, s.obs
        while True:
            if st.done:
                with s.lock:
                    self.playing = False
                    self.ro_md.content += " · _finished: Reset to start again_"
                return
            t0 = time.perf_counter()
            with s.res.model_lock:
                if user_action is not None:
                    ro.user_step(st, user_action)
                else:
                    ro.step(st)
            dt = time.perf_counter() - t0
            if not s.worker.is_current(ticket) or st is not self.rollout:
                return
            with s.lock:
                rec = self._record(st, dt, "user" if user_action is not None else "policy")
                self.rollout_log.append(rec)
                s._set(self.timeline, max=max(len(self.rollout_log) - 1, 1), value=len(self.rollout_log) - 1)
                self.timeline.disabled = False
                self.draw_record(o, st, len(self.rollout_log) - 1)
            if user_action is not None or not self.playing or st.done:
                if st.done:
                    self.playing = False
                return

    def _record(self, st, dt: float, control: str) -> dict:
        summary = ro.summarize(st)
        rec = {"step": st.steps, "decision": st.decisions, "control": control, "mode": st.config.mode, "pose": st.pose.copy(), "frame": st.history[-1],
               "ate": summary["ate"], "rpe": summary["rpe"], "distance_to_goal_m": summary["final_distance_m"],
               "success": summary["success"], "collisions": summary["collisions"], "done": st.done,
               "reason": summary["reason"], "decision_ms": 1e3 * dt, "path": np.stack(st.path)}  # fmt: skip
        lp = st.last_plan
        if lp is not None and st.config.mode != "replay" and control == "policy":
            start = np.asarray(st.path[-1 - min(st.config.execute, len(st.path) - 1)])  # the pose the decision was made at
            c, n = lp.candidates.shape[:2]
            xy, _ = to_world((np.asarray(lp.candidates)[..., :2] * st.data.spacing).reshape(-1, 2), np.asarray(lp.candidates)[..., 2].reshape(-1),
                             start[:2], float(start[2]))  # fmt: skip
            rec.update(candidates=lp.candidates, world_xy=xy.reshape(c, n, 2), decision_pose=start, scores=lp.scores, chosen=lp.index,
                       probs=lp.probs, explanation=lp.explanation,
                       imagined=lp.frames[lp.index] if lp.frames is not None else None)  # fmt: skip
        return rec

    # ------------------------------------------------------------------ drawing a recorded step
    def _on_timeline(self) -> None:
        if not self.rollout_log or self.rollout is None:
            return
        i = self.s._int(self.timeline, 0, len(self.rollout_log) - 1)
        self.draw_record(self.s.obs, self.rollout, i)

    def draw_record(self, o: Observation, st, i: int, scene=None) -> None:
        """Step `i` of the recording: the path so far, the robot there, the decision's candidates."""
        s = self.s
        live = scene is None
        scene = scene or s.client.scene
        rec = self.rollout_log[i]
        ex = rec["path"]  # (S+1, 3) executed world poses up to this step
        p3 = np.concatenate([ex[:, :2], np.full((len(ex), 1), PATH_Z + 0.04)], 1)
        scene.remove_by_name("/rollout/decision")
        if len(p3) >= 2:
            scene.add_line_segments("/rollout/path", np.stack([p3[:-1], p3[1:]], 1), colors=(255, 140, 0), thickness=0.07)
        gt = np.asarray(st.data.gt_poses)
        g3 = np.concatenate([gt[:, :2], np.full((len(gt), 1), PATH_Z + 0.035)], 1)
        scene.add_line_segments("/rollout/reference", np.stack([g3[:-1], g3[1:]], 1), colors=(40, 200, 90), thickness=0.03)
        s.frustum("/rollout/robot", o, ex[-1], rec["frame"], (255, 140, 0), 0.4, scene=scene)
        if "world_xy" in rec:
            cols = views.intent_colors(rec["probs"]) if rec.get("probs") is not None else None
            for k, xy in enumerate(rec["world_xy"]):
                chosen = k == rec["chosen"]
                col = CHOSEN_RGB if chosen else (tuple(int(v) for v in cols[k]) if cols is not None else (160, 160, 255))
                pts = np.concatenate([rec["decision_pose"][None, :2], xy])
                scene.add_spline_catmull_rom(f"/rollout/decision/c{k}", np.concatenate([pts, np.full((len(pts), 1), PATH_Z + 0.05)], 1),
                                             color=col, thickness=0.07 if chosen else 0.03)  # fmt: skip
        if not live:
            return
        tiles = [rec["frame"], st.data.goal_frame]
        if rec.get("imagined") is not None:
            tiles += list(rec["imagined"])
        self.ro_img.image = views.grid([tiles], [f"step {rec['step']} | goal" + (" | imagined chosen" if rec.get("imagined") is not None else "")])

        def f(x):
            return "n/a" if x is None or not np.isfinite(x) else f"{x:.3f}"

        status = "**success**" if rec["success"] else (f"**stopped: {rec['reason']}**" if rec["done"] else "running")
        scores = ""
        if rec.get("scores") is not None:
            sc = np.asarray(rec["scores"], float)
            scores = "\n\nscores: " + " · ".join(("**" if k == rec["chosen"] else "") + f"c{k} {v:.3g}" + ("**" if k == rec["chosen"] else "")
                                                 for k, v in enumerate(sc) if np.isfinite(v))  # fmt: skip
        self.ro_md.content = (
            f"**{st.config.mode}** · recorded step {i} of {len(self.rollout_log) - 1} (robot step {rec['step']} / budget {st.budget}) · "
            f"control: {rec['control']} · views from {'reality' if rec.get('mode') == 'closed_loop' else 'imagination' if rec.get('mode') == 'imagined' else 'the recording'} · {status}\n\n"
            f"ATE {f(rec['ate'])} · RPE {f(rec['rpe'])} (spacing units) · distance to goal {rec['distance_to_goal_m']:.2f} m · "
            f"collisions {rec['collisions']} · {rec['decision_ms']:.0f} ms / decision" + scores
            + (f"\n\n{rec['explanation']}" if rec.get("explanation") else "")
        )
        s.follow(ex[-1])
        s.client.flush()

    # ------------------------------------------------------------------ export
    def _json_record(self) -> dict:
        s = self.s
        if self.rollout_log:
            record = {"kind": "rollout", "mode": self.rollout.config.mode if self.rollout else None,
                      "goal_pose": self.rollout.data.goal_pose if self.rollout else None,
                      "reference_poses": self.rollout.data.gt_poses if self.rollout else None,
                      "steps": [{k: v for k, v in r.items() if k not in ("frame", "path", "imagined")} for r in self.rollout_log]}  # fmt: skip
        elif s.tabs.teleop.teleop_frames:
            t = s.tabs.teleop
            record = {"kind": "teleop", "path_spacing_units": np.asarray(t.teleop.path) if t.teleop else []}
        else:
            raise ValueError("nothing to export yet: step a rollout (or drive in Teleop) first")
        if s.plan is not None:
            pv = s.plan
            record["plan"] = {"planner": pv.planner, "candidates": pv.candidates, "probs": pv.probs, "chosen": pv.chosen,
                              "scores": pv.scores, "scorer": pv.scorer, "world_xy": pv.world_xy, "world_yaw": pv.world_yaw}  # fmt: skip
        if s.obs is not None:
            record["observation"] = {"dataset": s.obs.traj.dataset, "trajectory": s.obs.traj.name, "t": s.obs.t,
                                     "pose": s.obs.pose, "spacing_m": s.obs.spacing}  # fmt: skip
        return record

    def export(self, kind: str) -> tuple[bytes, bytes]:
        """Send the current rollout (or, without one, the teleop drive) as a video + JSON download."""
        s = self.s
        record = self._json_record()
        frames = ([r["frame"] for r in self.rollout_log if r.get("frame") is not None] if record["kind"] == "rollout"
                  else list(s.tabs.teleop.teleop_frames))  # fmt: skip
        video = views.encode_video(frames, kind)
        js = views.dumps(record).encode()
        stem = f"navwm_{record['kind']}_{int(time.time())}"
        s.client.send_file_download(f"{stem}.{kind}", video)
        s.client.send_file_download(f"{stem}.json", js)
        s.say(f"exported {len(frames)} frames as {stem}.{kind} and {stem}.json")
        return video, js

    def export_page(self) -> bytes:
        """The recording as a standalone HTML page (viser's scene serialization, no server needed)."""
        s = self.s
        if not self.rollout_log or self.rollout is None:
            raise ValueError("nothing to export yet: step a rollout first")
        o, st = s.obs, self.rollout

        def steps(scene):
            if o.world is not None:
                scene.add_mesh_trimesh("/world/mesh", o.world.mesh)
            for i in range(len(self.rollout_log)):
                self.draw_record(o, st, i, scene=scene)
                yield

        page = standalone_page(steps, title=f"NavWM rollout {o.traj.dataset}/{o.traj.name}@{o.t}")
        stem = f"navwm_rollout_{int(time.time())}"
        s.client.send_file_download(f"{stem}.html", page)
        s.say(f"exported the recording ({len(self.rollout_log)} steps) as the standalone page {stem}.html")
        return page
