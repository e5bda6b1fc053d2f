"""The Observe tab (issue 6 stories 1-2; issue 16 item 1): which data, which frame, which goal, and the
scene, robot and goal in 3D.

The first view is a seen family's test scene (`first_dataset`): the unseen forest is all canopy from
above. Real robot data (no scene reference in meta.json, e.g. RECON / SCAND processed upstream) gets
a ground plane at z = 0 under its recorded path; closed-loop rollouts and floor-click goals are then
not offered (both render new views from the scene), and a notice at the top says so.
"""

from __future__ import annotations

import numpy as np
import viser

from app import safeio, views
from app.resources import camera_and_note, intrinsics_of, scene_ref
from app.state import GOAL_RGB, GROUND_RGB, PATH_Z, ROBOT_RGB, Goal, Observation, ground_plane, missing_labels
from app.validate import Refused, text, vector3
from navwm.constants import CLASS_ID, SEMANTIC_CLASSES
from navwm.data.gnm import GNMFormatError, Trajectory
from navwm.scenes.families import FAMILIES

GOAL_MODES = ("later frame", "dataset frame", "floor click", "no goal")
SPLITS = ("test", "train", "all")
WALKABLE = {CLASS_ID[c] for c in ("floor", "road", "sidewalk", "terrain")}
GOAL_OFFSET = (1, 60)  # frames; the server enforces it whatever the page sends


def first_dataset(datasets: list[str]) -> str:
    """The dataset the explorer opens on: the first seen scene family (in FAMILIES order) the folder
    has (benchmark datasets are named navwm_<family>), else its first dataset."""
    by_family = {d.lower().removeprefix("navwm_"): d for d in datasets}
    for name, info in FAMILIES.items():
        if info.role == "seen" and name in by_family:
            return by_family[name]
    return datasets[0]


class ObservePanel:
    def __init__(self, s, tabs):
        self.s = s
        gui = s.client.gui
        self.floor_goal: np.ndarray | None = None  # (3,) world pose picked by a click
        self._scene_key: tuple | None = None
        self._noted: set[str] = set()  # data notes already shown (e.g. a spacing fallback)
        cb = s._callback
        with tabs.add_tab("Observe", viser.Icon.EYE):
            with gui.add_folder("Observation"):
                roots = [str(p) for p in s.app.config.data_roots]
                self.root_dd = gui.add_dropdown("Data folder", roots, initial_value=roots[0])
                self.root_dd.on_update(cb("root", s._selecting(self._on_root)))
                self.root_text = gui.add_text("Open GNM folder", "", hint="path of any GNM / visualnav-transformer root")
                self.root_btn = gui.add_button("Open folder", icon=viser.Icon.FOLDER_OPEN)
                self.root_btn.on_click(cb("open", s._selecting(self._on_open_folder)))
                self.dataset_dd = gui.add_dropdown("Dataset", ("-",))
                self.dataset_dd.on_update(cb("dataset", s._selecting(self._on_dataset)))
                self.split_dd = gui.add_dropdown("Split", SPLITS, initial_value="test")
                self.split_dd.on_update(cb("split", s._selecting(self._on_dataset)))
                self.traj_dd = gui.add_dropdown("Trajectory", ("-",))
                self.traj_dd.on_update(cb("traj", s._selecting(self._on_traj)))
                self.t_slider = gui.add_slider("Timestep", 0, 1, 1, 0)
                self.t_slider.on_update(cb("timestep", s._selecting(self._on_timestep)))
                self.obs_img = gui.add_image(views.blank_tile(text="no data"), label="context … current")
            with gui.add_folder("Goal"):
                self.goal_dd = gui.add_dropdown("Goal", GOAL_MODES, initial_value="later frame")
                self.goal_offset = gui.add_slider("Goal offset (frames)", *GOAL_OFFSET, 1, 12)
                self.goal_traj_dd = gui.add_dropdown("Goal trajectory", ("-",), visible=False)
                self.goal_frame = gui.add_slider("Goal frame", 0, 1, 1, 0, visible=False)
                for h in (self.goal_dd, self.goal_offset, self.goal_frame):
                    h.on_update(cb("goal", self.on_goal))
                self.goal_traj_dd.on_update(cb("goal-traj", lambda: (self._on_goal_traj(), self.on_goal())))
                self.goal_hint = gui.add_markdown("", visible=False)
                self.goal_img = gui.add_image(views.blank_tile(text="no goal"), label="goal")

        @s.client.scene.on_click()
        def _(event: viser.SceneClickEvent) -> None:
            origin, direction = event.ray_origin, event.ray_direction
            s._later("click", lambda: self.on_scene_click(origin, direction))

    def selection_handles(self) -> tuple:
        return (self.root_dd, self.dataset_dd, self.split_dd, self.traj_dd, self.t_slider, self.goal_traj_dd, self.goal_frame)

    # ------------------------------------------------------------------ data selection
    def start(self) -> None:
        self.s._later("root", self.s._selecting(lambda: self._on_root(first=True)))

    def _root_path(self) -> str:
        return self.s._pick(self.root_dd)  # only folders the server listed or let this tab open

    def _on_open_folder(self) -> None:
        path = text(self.root_text.value, self.root_text.label).strip()
        if not path:
            raise ValueError("type the path of a GNM folder first")
        p = self.s.app.allowed_folder(path)  # Refused outside --allow-root (app/main.py)
        self.s.res.datasets(p)  # raises GNMFormatError naming the folder when it holds no GNM data
        opts = tuple(dict.fromkeys((*self.root_dd.options, str(p))))
        self.s._set(self.root_dd, options=opts, value=str(p))
        self._on_root()

    def _on_root(self, first: bool = False) -> None:
        ds = self.s.res.datasets(self._root_path()) or ["-"]
        self.s._set(self.dataset_dd, options=tuple(ds), value=first_dataset(ds) if first else ds[0])
        self._on_dataset()

    def _traj_names(self, dataset: str) -> list[str]:
        root = self.s.res.root(self._root_path())
        split = self.s._pick(self.split_dd, SPLITS)
        names: list[str] = []
        for sp in ("train", "test") if split == "all" else (split,):
            try:
                names += root.traj_names(dataset, sp)
            except GNMFormatError:
                pass
        if not names:  # folders without split files (upstream roots): list the dataset folder
            d = root.root / dataset
            names = safeio.timed(lambda: sorted(p.name for p in d.iterdir() if (p / "traj_data.pkl").is_file()) if d.is_dir() else [], str(d))
        return names

    def _on_dataset(self) -> None:
        ds = self.s._pick(self.dataset_dd)
        if ds == "-":
            raise GNMFormatError(f"{self._root_path()}: no datasets found")
        names = self._traj_names(ds)
        if not names:
            self.s._set(self.traj_dd, options=("-",), value="-")
            raise GNMFormatError(f"{self._root_path()}/{ds}: no trajectories in split '{self.split_dd.value}'")
        self.s._set(self.traj_dd, options=tuple(names), value=names[0])
        self.s._set(self.goal_traj_dd, options=tuple(names), value=names[0])
        self._on_traj()

    def _on_traj(self) -> None:
        tr = self.load_traj(self.s._pick(self.traj_dd))
        t0 = min(self.s.context_len(), len(tr) - 1)
        self.s._set(self.t_slider, max=max(len(tr) - 1, 1), value=t0)
        self._on_goal_traj()
        self._on_timestep()

    def load_traj(self, name: str) -> Trajectory:
        if name == "-":
            raise GNMFormatError("no trajectory selected")
        return self.s.res.trajectory(self._root_path(), self.s._pick(self.dataset_dd), name)

    def observation(self) -> Observation:
        res = self.s.res
        tr = self.load_traj(self.s._pick(self.traj_dd))
        t = self.s._int(self.t_slider, 0, len(tr) - 1)
        m = self.s.context_len()
        ctx = np.stack([res.frame(tr.frames[max(i, 0)]) for i in range(t - m, t)])
        spacing, note = res.spacing(self._root_path(), tr.dataset)
        ref = scene_ref(tr)
        world = res.world(*ref) if ref is not None else None
        pose = np.array([tr.position[t, 0], tr.position[t, 1], tr.yaw[t]])
        cam_note = camera_and_note(tr)[1]  # a meta.json camera the app cannot use, and what it uses instead
        note = "; ".join(n for n in (note, cam_note) if n)
        return Observation(tr, t, ctx, res.frame(tr.frames[t]), spacing, pose, world, note)

    def _on_timestep(self) -> None:
        s = self.s
        s.obs = o = self.observation()
        self.obs_img.image = views.grid([[*o.context, o.obs]], [f"{o.traj.name} t={o.t}"])
        self._draw_world(o)
        self.draw_robot(o)
        self._apply_availability(o)
        if o.note and o.note not in self._noted:  # once per tab, not at every timestep
            self._noted.add(o.note)
            s.say(o.note, "warn")
        s.observation_changed()

    # ------------------------------------------------------------------ what is on, and why
    def goal_modes(self, o: Observation) -> tuple[str, ...]:
        """Goal modes offered for `o`: a floor click needs the scene to render the goal view."""
        return tuple(m for m in GOAL_MODES if m != "floor click" or o.world is not None)

    def _apply_availability(self, o: Observation) -> None:
        """Offer only the goal / rollout modes this trajectory (and checkpoint) supports, and show the
        data notice explaining what is off for real robot data (mixed roots: per trajectory)."""
        s = self.s
        s._set(self.goal_dd, options=self.goal_modes(o))
        s.tabs.rollout.apply_observation(o)
        if o.world is not None:
            s.data_notice.visible = False
            s.data_notice.content = ""
            return
        tr = o.traj
        labels = missing_labels(tr)
        no_labels = (f"; **ground-truth {' and '.join(labels)}** (this folder has no {' / '.join(labels)} labels: "
                     "`navwm-label` writes them)" if labels else "")  # fmt: skip
        s.data_notice.content = (
            f"**Real robot data: no 3D scene.** `{tr.dataset}/{tr.name}` has no scene reference (no benchmark meta.json), "
            f"so its recorded path is drawn on a ground plane at z = 0. Off here: **closed-loop rollout** and "
            f"**floor-click goals** (both render new views from the scene){no_labels}. Frames, plans, imagined frames, "
            f"predicted depth / semantics, imagined and replay rollouts and teleop work."
        )
        s.data_notice.visible = True

    # ------------------------------------------------------------------ goal
    def _on_goal_traj(self) -> None:
        name = self.s._pick(self.goal_traj_dd)
        if name == "-":
            return
        tr = self.load_traj(name)
        self.s._set(self.goal_frame, max=max(len(tr) - 1, 1), value=self.s._int(self.goal_frame, 0, len(tr) - 1, fix=False))

    def on_goal(self) -> None:
        s = self.s
        if s.obs is None:
            return
        mode = s._pick(self.goal_dd, self.goal_modes(s.obs))
        self.goal_offset.visible = mode == "later frame"
        self.goal_traj_dd.visible = self.goal_frame.visible = mode == "dataset frame"
        self.goal_hint.visible = mode == "floor click"
        if mode == "floor click":
            self.goal_hint.content = ("Click the floor in the 3D view to place the goal." if s.obs.world is not None
                                      else "Floor clicks need a benchmark scene; this dataset has none.")  # fmt: skip
        s.goal = self._goal(mode)
        self.goal_img.image = views.grid([[s.goal.image if s.goal.image is not None else views.blank_tile(text="no goal")]], [s.goal.label])
        self._draw_goal()
        s.tabs.plan.maybe_replan()

    def _goal(self, mode: str) -> Goal:
        s, o, res = self.s, self.s.obs, self.s.res
        if mode == "no goal":
            return Goal(None, None, "no goal")
        if mode == "later frame":
            offset = s._int(self.goal_offset, *GOAL_OFFSET)  # -10 would wrap round to a frame near the end
            want, last = o.t + offset, len(o.traj) - 1
            if want > last:
                s.say(f"goal t+{offset} = frame {want} is beyond the end of {o.traj.name} "
                      f"({len(o.traj)} frames): using its last frame {last}", "warn")  # fmt: skip
                want = last
            return Goal(res.frame(o.traj.frames[want]), traj_pose(o.traj, want), f"frame {want}", index=want)
        if mode == "dataset frame":
            tr = self.load_traj(s._pick(self.goal_traj_dd))
            i = s._int(self.goal_frame, 0, len(tr) - 1)
            same_world = tr.name == o.traj.name or (scene_ref(tr) is not None and scene_ref(tr) == scene_ref(o.traj))
            return Goal(res.frame(tr.frames[i]), traj_pose(tr, i) if same_world else None, f"{tr.name} #{i}",
                        index=i if tr.name == o.traj.name and tr.dataset == o.traj.dataset else None)  # fmt: skip
        if mode == "floor click":
            if self.floor_goal is None or o.world is None:
                return Goal(None, None, "click the floor")
            img = o.world.renderer.render(self.floor_goal, intrinsics_of(o.traj)).rgb[0]
            return Goal(img, self.floor_goal.copy(), "floor goal")
        raise ValueError(f"unknown goal mode {mode!r}")

    def on_scene_click(self, origin: np.ndarray, direction: np.ndarray) -> None:
        """A click in the 3D view: in "floor click" goal mode, cast it into the scene and place the goal."""
        if self.goal_dd.value != "floor click":
            return
        origin, direction = vector3(origin, "click origin"), vector3(direction, "click direction")
        if not np.linalg.norm(direction) > 0:
            raise Refused("click direction: a zero vector")
        o = self.s.obs
        if o is None or o.world is None:
            raise ValueError("floor clicks need a benchmark scene (this trajectory has no scene in meta.json)")
        hits = o.world.renderer.cast(origin, direction)
        if not bool(hits.hit[0]):
            raise ValueError("that click hit open sky: click on the floor to place a goal")
        cls = int(o.world.scene.face_class[hits.face[0]])
        if cls not in WALKABLE:
            raise ValueError(f"that click hit {SEMANTIC_CLASSES[cls]}, not the floor: click on the floor to place a goal")
        p = hits.point[0].astype(np.float64)
        yaw = float(np.arctan2(p[1] - o.pose[1], p[0] - o.pose[0]))  # the goal camera faces away from the robot
        self.floor_goal = np.array([p[0], p[1], yaw])
        self.s.say(f"goal placed on the {SEMANTIC_CLASSES[cls]} at ({p[0]:.2f}, {p[1]:.2f})")
        self.on_goal()

    # ------------------------------------------------------------------ drawing
    def _draw_world(self, o: Observation) -> None:
        scene = self.s.client.scene
        # Benchmark trajectories share their scene's mesh; real robot data gets a ground plane per
        # trajectory (each one is in its own odometry frame, so the plane is fitted to its path).
        key = ("scene", o.traj.dataset, scene_ref(o.traj)) if o.world is not None else ("plane", str(o.traj.directory), o.traj.dataset, o.traj.name)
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
            self.s._camera_set = False
        # Recorded path of the trajectory: past (grey) and future (green).
        t, pos = o.t, o.traj.position
        p3 = np.concatenate([pos, np.full((len(pos), 1), PATH_Z)], 1)
        scene.remove_by_name("/obs/past")
        scene.remove_by_name("/obs/future")
        if t > 0:
            scene.add_line_segments("/obs/past", np.stack([p3[:t], p3[1 : t + 1]], 1), colors=(150, 150, 150), thickness=0.04)
        if t < len(pos) - 1:
            scene.add_line_segments("/obs/future", np.stack([p3[t:-1], p3[t + 1 :]], 1), colors=(40, 200, 90), thickness=0.05)

    def draw_robot(self, o: Observation, pose: np.ndarray | None = None, image: np.ndarray | None = None) -> None:
        pose = o.pose if pose is None else pose
        self.s.frustum("/obs/robot", o, pose, o.obs if image is None else image, ROBOT_RGB, 0.45)
        self.s.client.scene.add_icosphere("/obs/robot_base", radius=0.18, color=ROBOT_RGB, position=(pose[0], pose[1], 0.18))

    def _draw_goal(self) -> None:
        scene = self.s.client.scene
        scene.remove_by_name("/goal")
        g, o = self.s.goal, self.s.obs
        if g is None or g.pose is None:
            return
        scene.add_icosphere("/goal/marker", radius=0.22, color=GOAL_RGB, position=(g.pose[0], g.pose[1], 0.22))
        if g.image is not None:
            self.s.frustum("/goal/view", o, g.pose, g.image, GOAL_RGB, 0.35)


def traj_pose(tr: Trajectory, i: int) -> np.ndarray:
    return np.array([tr.position[i, 0], tr.position[i, 1], tr.yaw[i]])
