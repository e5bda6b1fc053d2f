"""The Models tab (issue 16 item 3): which checkpoint this tab uses, and two checkpoints side by side.

The picker lists the checkpoint folders (a config.json inside) under the server's checkpoint roots
(the folder holding `--checkpoint`, e.g. checkpoints/, and the `--allow-root` folders); any other
folder typed in is opened only when it lies inside those roots (`ExplorerApp.allowed_checkpoint`).
Compare runs `navwm.explore.decide` for this tab's checkpoint and the other one on the same
observation, goal and settings (each planner / scorer falls back to what a baseline can run) and shows
their candidates in 3D (the other's in blue), their chosen candidates' imagined frames and their
scores side by side.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import viser

from app import views
from app.panels.plan import planner_options
from app.state import PATH_Z, PlanView
from app.validate import text
from navwm.explore import decide

OTHER_RGB = (40, 120, 255)


def list_checkpoints(roots) -> list[str]:
    """Checkpoint folders (holding config.json) directly inside `roots`, and the roots themselves."""
    out = []
    for r in roots:
        r = Path(r)
        if (r / "config.json").is_file():
            out.append(str(r))
        if r.is_dir():
            out += [str(d) for d in sorted(r.iterdir()) if d.is_dir() and (d / "config.json").is_file()]
    return list(dict.fromkeys(out))


class ModelsPanel:
    def __init__(self, s, tabs):
        self.s = s
        gui = s.client.gui
        cb = s._callback
        found = list_checkpoints(s.app.config.checkpoint_roots)
        current = str(s.model.checkpoint)
        opts = tuple(dict.fromkeys([current, *found]))
        self.compare_view: PlanView | None = None
        with tabs.add_tab("Models", viser.Icon.GIT_COMPARE):
            self.ckpt_dd = gui.add_dropdown("Checkpoint", opts, initial_value=current)
            self.ckpt_dd.on_update(cb("checkpoint", self._on_checkpoint))
            self.ckpt_text = gui.add_text("Open checkpoint folder", "", hint="a folder with config.json inside the checkpoint roots")
            self.ckpt_btn = gui.add_button("Open checkpoint", icon=viser.Icon.FOLDER_OPEN)
            self.ckpt_btn.on_click(cb("checkpoint-open", self._on_open))
            gui.add_markdown("**Compare** this tab's checkpoint with another on the same observation and goal.")
            other = next((o for o in opts if o != current), current)
            self.other_dd = gui.add_dropdown("Compare with", opts, initial_value=other)
            self.compare_btn = gui.add_button("Compare", icon=viser.Icon.GIT_COMPARE, color="blue")
            self.compare_btn.on_click(cb("compare", self.request_compare))
            self.compare_md = gui.add_markdown("_no comparison yet_")
            self.compare_img = gui.add_image(views.blank_tile(text="compare first"), label="chosen candidate's imagined frames, per checkpoint")

    def _on_open(self) -> None:
        s = self.s
        path = text(self.ckpt_text.value, self.ckpt_text.label).strip()
        if not path:
            raise ValueError("type the path of a checkpoint folder first")
        p = s.app.allowed_checkpoint(path)  # Refused outside the checkpoint roots
        if not (p / "config.json").is_file():
            raise ValueError(f"{p}: not a checkpoint folder (no config.json)")
        opts = tuple(dict.fromkeys((*self.ckpt_dd.options, str(p))))
        s._set(self.other_dd, options=opts)
        s._set(self.ckpt_dd, options=opts, value=str(p))
        self._on_checkpoint()

    def _on_checkpoint(self) -> None:
        s = self.s
        path = s._pick(self.ckpt_dd)
        entry = s.res.model(path)
        err = entry.error
        if err is not None:
            raise ValueError(err)
        if entry is not s.model:
            s.worker.forget_casts()  # the old checkpoint's bfloat16 weight copies
        s.model = entry
        s.plan = None
        s.client.scene.remove_by_name("/plan")
        s.apply_model()
        s.say(f"this tab now uses `{entry.checkpoint}` ({entry.precision})")
        s.tabs.plan.maybe_replan()

    def request_compare(self):
        s = self.s
        if s.obs is None:
            raise ValueError("select an observation first")
        other = s.res.model(s._pick(self.other_dd))
        for e in (s.model, other):
            if e.error is not None:
                raise ValueError(e.error)
        settings, obs, goal, mine = s.tabs.plan.settings(), s.obs, s.goal, s.model
        return s.worker.submit("compare", lambda ticket: self._job(ticket, obs, goal, settings, mine, other))

    def _job(self, ticket, obs, goal, settings, mine, other) -> None:
        s = self.s
        out = []
        for entry in (mine, other):
            policies, scorers, default = planner_options(entry.capabilities())
            st = dataclasses.replace(settings, policy=settings.policy if settings.policy in policies else policies[0],
                                     scorer=settings.scorer if settings.scorer in scorers else default, top_k=None)  # fmt: skip
            with s.res.model_lock:
                d = decide(entry.predictor(), obs.context, obs.obs, goal.image if goal is not None else None, st, obs.spacing)
            out.append(PlanView.of(d, obs, goal, str(entry.checkpoint)))
            if not s.worker.is_current(ticket):
                return
        with s.lock:
            self.compare_view = out[1]
            self.draw(out)

    def draw(self, views_: list[PlanView]) -> None:
        s = self.s
        scene = s.client.scene
        scene.remove_by_name("/compare")
        other = views_[1]
        o = other.obs
        for k in range(len(other.candidates)):
            pts = np.concatenate([o.pose[None, :2], other.world_xy[k]])
            chosen = k == other.chosen
            scene.add_spline_catmull_rom(f"/compare/cand_{k}", np.concatenate([pts, np.full((len(pts), 1), PATH_Z + 0.03)], 1),
                                         color=OTHER_RGB, thickness=0.08 if chosen else 0.025)  # fmt: skip
        if other.chosen is not None:
            scene.add_label("/compare/label", f"{Path(other.checkpoint).name}: {other.label(other.chosen)}",
                            position=(*other.world_xy[other.chosen, -1], 0.5))  # fmt: skip
        rows, labels, lines = [], [], []
        for v in views_:
            name = Path(v.checkpoint).name
            k = v.chosen if v.chosen is not None else int(np.argmax(v.rank_key))
            rows.append([v.obs.obs] + (list(v.frames[k]) if v.frames is not None else [views.blank_tile(text="no world model")]))
            labels.append(f"{name}: c{k}")
            sc = "" if v.scores is None else " · ".join(f"c{i} {x:.3g}" for i, x in enumerate(v.scores) if np.isfinite(x))
            lines.append(f"**{name}** ({v.planner}, scorer `{v.scorer or 'n/a'}`): chosen **c{k}**"
                         + (f" p={v.probs[k]:.2f}" if v.probs is not None else "") + (f"\n\nscores: {sc}" if sc else "")
                         + f"\n\n{v.explanation}")  # fmt: skip
        self.compare_img.image = views.grid(rows, labels, size=96)
        a, b = views_
        agree = a.chosen is not None and b.chosen is not None and np.allclose(a.candidates[a.chosen], b.candidates[b.chosen], atol=1e-3)
        lines.append("the two choose the same path" if agree else "the two choose different paths (this tab's in orange, the other's in blue)")
        self.compare_md.content = "\n\n".join(lines)
        s.client.flush()
