"""Topological mode: nodes along the recorded route, localisation by the critic among nearby nodes,
the next node as subgoal, and the closed loop driven through the goal-provider hook."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from navwm.eval import rollout as R
from navwm.eval import topological as T
from navwm.inference import Prediction
from navwm.render import CameraIntrinsics, Renderer
from navwm.scenes import Material, SceneBuilder

SIZE = 16
FAR = 100.0


def route_images(length: int) -> np.ndarray:
    """Frame i of the route is a constant image of value 2 i (so its 'latent' codes the index)."""
    return np.stack([np.full((SIZE, SIZE, 3), 2 * i, np.uint8) for i in range(length)])


class IndexCritic:
    """A stub predictor: latents code the route index; the critic's distance is goal index minus frame
    index when the goal lies ahead, FAR when it lies behind (what the trained critic is taught)."""

    def __init__(self):
        self.critic = object()

    def encode_images(self, images):
        a = np.asarray(images, np.float32)
        a = a[None] if a.ndim == 3 else a
        return torch.from_numpy(a[..., 0].mean((1, 2)) / 2.0)[:, None, None, None].expand(-1, 1, 2, 2).clone()  # (F, 1, 2, 2)

    def goal_distance(self, latents, goals):
        z = torch.as_tensor(latents)[:, 0, 0, 0]
        g = torch.as_tensor(goals)
        g = (g[None] if g.ndim == 3 else g)[:, 0, 0, 0]
        d = g - z
        return torch.where(d >= 0, d, torch.full_like(d, FAR)).numpy()


def test_nodes_localisation_and_subgoal():
    np.testing.assert_array_equal(T.node_indices(10, 4), [0, 4, 8, 9])  # the goal frame is always a node
    np.testing.assert_array_equal(T.node_indices(9, 4), [0, 4, 8])
    p = IndexCritic()
    g = T.build_graph(route_images(30), p, every=4)
    np.testing.assert_array_equal(g.route_index, [0, 4, 8, 12, 16, 20, 24, 28, 29])
    nav = T.TopologicalNavigator(g, p, T.TopoConfig(every=4, radius=2, lookahead=1, reached_steps=2.0))
    # At frame 5: nodes 0..2 searched (frames 0, 4, 8); frame 8 is the nearest ahead (3 steps) -> node 2; subgoal node 3.
    j, img = nav.subgoal(route_images(30)[5])
    assert nav.current == 2 and j == 3 and (img == 2 * 12).all()
    assert nav.log[-1]["searched"] == [0, 1, 2] and nav.log[-1]["distances"] == [FAR, FAR, 3.0]
    # At frame 11 (1 step before node 3): localised at node 3, subgoal node 4 (5 steps away) ...
    assert nav.subgoal(route_images(30)[11])[0] == 4 and nav.current == 3
    # ... unless a subgoal under reached_steps counts as passed: then the one after it.
    nav.config = T.TopoConfig(every=4, radius=2, lookahead=0, reached_steps=2.0)
    assert nav.subgoal(route_images(30)[11])[0] == 4
    # The search stays within `radius` nodes: from node 3, frame 27 cannot localise at node 7.
    nav.config = T.TopoConfig(every=4, radius=1, lookahead=1)
    nav.subgoal(route_images(30)[27])
    assert nav.current <= 4
    # Never past the goal node.
    nav.current = 8
    assert nav.subgoal(route_images(30)[29])[0] == 8


def test_empty_graph_and_missing_critic_are_refused():
    p = IndexCritic()
    with pytest.raises(T.TopologicalError, match="empty route"):
        T.build_graph(np.zeros((0, SIZE, SIZE, 3), np.uint8), p)
    empty = T.TopoGraph(images=np.zeros((0, SIZE, SIZE, 3), np.uint8), latents=torch.zeros(0, 1, 2, 2), route_index=np.zeros(0, int))
    with pytest.raises(T.TopologicalError, match="empty topological graph"):
        T.TopologicalNavigator(empty, p)
    g = T.build_graph(route_images(5), p)
    with pytest.raises(T.TopologicalError, match="has none"):
        T.TopologicalNavigator(g, SimpleNamespace(critic=None))
    with pytest.raises(T.TopologicalError, match=r"\(L, H, W, 3\) RGB, got shape \(5, 16, 16\)"):
        T.build_graph(np.zeros((5, SIZE, SIZE), np.uint8), p)
    with pytest.raises(T.TopologicalError, match="every >= 1"):
        T.TopoConfig(every=0)


FLOOR = Material("floor", "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5)
WALL = Material("wall", "brick", (0.7, 0.3, 0.2), (0.8, 0.8, 0.8), 0.25)


class RecordingStub(IndexCritic):
    """Straight-ahead proposals (no world model); records the goal image of every decision."""

    def __init__(self):
        super().__init__()
        self.cfg = SimpleNamespace(frames=SimpleNamespace(context=1, horizon=2, image_size=SIZE, spacing=0.25))
        self.has_trajectory, self.has_world_model, self.has_reasoning = True, False, False
        self.device = torch.device("cpu")
        self.network_modules = dict
        self.goals: list[np.ndarray] = []

    def encode(self, context, obs, goal=None):
        self.goals.append(np.asarray(goal))

    def predict(self, context, obs, goal=None, spacing=None, imagine=True, reason=True, steps=None, seed=0, encoded=None):
        wp = np.array([[[1, 0, 0], [2, 0, 0]]], float)
        return Prediction(waypoints=wp, probs=np.array([1.0]), targets=wp[:, -1, :2], anchors=None, spacing=spacing)


def test_closed_loop_takes_its_goals_from_the_graph():
    b = SceneBuilder("topo-test")
    b.add_quad((-2.0, -3.0), (10.0, 3.0), 0.0, "floor", FLOOR)
    for a, c in (((-2, -3), (10, -3)), ((10, -3), (10, 3)), ((10, 3), (-2, 3)), ((-2, 3), (-2, -3))):
        b.add_wall(a, c, WALL, height=2.5)
    scene = b.build()
    intr = CameraIntrinsics.from_fov(SIZE, SIZE, 90.0)
    gt = np.array([[0.25 * i, 0.0, 0.0] for i in range(13)])
    frames = Renderer(scene).render(gt, intr).rgb
    data = R.EpisodeData(id="t/ep", group="seen", start_pose=gt[0], goal_pose=gt[-1], context=frames[:1], obs=frames[0], goal_frame=frames[-1],
                         spacing=0.25, gt_poses=gt, recorded_frames=frames, scene=scene, intrinsics=intr, camera_height=scene.camera_height)  # fmt: skip
    stub = RecordingStub()
    res = T.topological_rollout(data, stub, R.RolloutConfig(mode="closed_loop", policy="intent"), T.TopoConfig(every=4))
    assert res["success"] and res["goal_mode"] == "topological" and res["graph_nodes"] == 4  # frames 0, 4, 8, 12
    nodes = T.node_indices(len(frames), 4)
    assert len(stub.goals) == res["decisions"] == len(res["subgoals"])
    for goal, log in zip(stub.goals, res["subgoals"]):
        np.testing.assert_array_equal(goal, frames[nodes[log["subgoal"]]])  # every decision's goal is a graph node
    assert all(0 <= log["subgoal"] < res["graph_nodes"] for log in res["subgoals"])
