"""Topological navigation mode (what ViNT / NoMaD deploy with; issue 14): a graph of subgoal images
along the recorded route of an episode, the goal-progress critic choosing the next subgoal.

    build_graph(images, predictor, every, poses)   nodes = every `every`-th recorded frame from the
                                                   start, the goal frame always the last node; their
                                                   VAE latents encoded once
    TopologicalNavigator(graph, predictor, cfg)    per decision: localise = argmin over the nodes
                                                   within `radius` of the last localised node of the
                                                   critic's distance D(obs, node) (steps); subgoal = the
                                                   node `lookahead` after it, one more while the
                                                   critic says the subgoal is under `reached_steps`
                                                   away (never past the goal node)
    topological_rollout(data, predictor, rollout_config, topo_config)
                                                   the closed loop (navwm.eval.rollout) with the
                                                   navigator as its goal provider: success is still
                                                   measured at the episode's goal position

The graph is a chain (a recorded route has one order), so "nearby nodes" are index neighbours.
The localisation only ever moves forward by at most `radius` nodes or back by `radius`, as in
ViNT's deployment, so one bad critic reading cannot jump to the far end of the route.

Letters: V nodes, C latent channels, h latent size, H x W pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


class TopologicalError(ValueError):
    """The graph or the navigator was given something it cannot use."""


@dataclass
class TopoConfig:
    every: int = 4  # recorded steps between two nodes
    radius: int = 2  # nodes searched each side of the last localised node
    lookahead: int = 1  # the subgoal is this many nodes after the localised one
    reached_steps: float = 2.0  # a subgoal the critic puts closer than this is passed: aim at the next

    def __post_init__(self):
        if self.every < 1 or self.radius < 0 or self.lookahead < 0:
            raise TopologicalError(f"TopoConfig needs every >= 1, radius >= 0, lookahead >= 0; got {self.every}, {self.radius}, {self.lookahead}")
        if not self.reached_steps >= 0:
            raise TopologicalError(f"TopoConfig.reached_steps must be >= 0, got {self.reached_steps}")


@dataclass
class TopoGraph:
    images: np.ndarray  # (V, H, W, 3) uint8 subgoal images, start side first, the goal last
    latents: torch.Tensor  # (V, C, h, w)
    route_index: np.ndarray  # (V,) which recorded frame each node is
    poses: np.ndarray | None = None  # (V, 3) world poses of the nodes (display / analysis only; never used to localise)

    def __len__(self) -> int:
        return len(self.images)


def node_indices(length: int, every: int) -> np.ndarray:
    """Recorded-frame indices of the nodes of a route of `length` frames: 0, every, 2 every, ..., and the last frame."""
    if length < 1:
        raise TopologicalError(f"a topological graph needs a route of at least one frame, got {length}")
    idx = np.arange(0, length, every)
    return idx if idx[-1] == length - 1 else np.append(idx, length - 1)


def build_graph(images, predictor, every: int = 4, poses=None) -> TopoGraph:
    """images (L, H, W, 3) uint8 recorded frames of the route, start to goal -> the chain graph."""
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[-1] != 3:
        raise TopologicalError(f"route images must be (L, H, W, 3) RGB, got shape {a.shape}")
    if len(a) == 0:
        raise TopologicalError("an empty route: a topological graph needs at least the goal image")
    idx = node_indices(len(a), every)
    lat = predictor.encode_images(a[idx])  # (V, C, h, w)
    p = None if poses is None else np.asarray(poses, np.float64)[idx]
    return TopoGraph(images=a[idx], latents=lat, route_index=idx, poses=p)


@dataclass
class TopologicalNavigator:
    """Chooses the subgoal image of each decision (RolloutState.goal_provider)."""

    graph: TopoGraph
    predictor: object
    config: TopoConfig = field(default_factory=TopoConfig)
    current: int = 0  # the last localised node
    log: list[dict] = field(default_factory=list)  # per decision: localised node, subgoal node, the distances read

    def __post_init__(self):
        if len(self.graph) == 0:
            raise TopologicalError("an empty topological graph: no subgoal to navigate to")
        if getattr(self.predictor, "critic", None) is None:
            raise TopologicalError("the topological mode localises with the goal-progress critic; this checkpoint has none (critic/)")

    def localise(self, obs_latent: torch.Tensor) -> tuple[int, np.ndarray, np.ndarray]:
        """obs_latent (C, h, w) -> (node index, searched node indices (V',), their distances (V',) steps)."""
        lo, hi = max(0, self.current - self.config.radius), min(len(self.graph), self.current + self.config.radius + 1)
        nodes = np.arange(lo, hi)
        z = torch.as_tensor(obs_latent)[None].expand(len(nodes), *obs_latent.shape)  # (V', C, h, w)
        d = np.asarray(self.predictor.goal_distance(z, self.graph.latents[lo:hi]), np.float64)  # (V',)
        self.current = int(nodes[int(np.argmin(d))])
        return self.current, nodes, d

    def subgoal(self, obs) -> tuple[int, np.ndarray]:
        """obs (H, W, 3) uint8 -> (subgoal node index, its image (H, W, 3))."""
        z = self.predictor.encode_images(obs)[0]  # (C, h, w)
        here, nodes, d = self.localise(z)
        last = len(self.graph) - 1
        j = min(last, here + self.config.lookahead)
        d_j = float(self.predictor.goal_distance(z[None], self.graph.latents[j])[0])
        while j < last and d_j < self.config.reached_steps:
            j += 1
            d_j = float(self.predictor.goal_distance(z[None], self.graph.latents[j])[0])
        self.log.append({"localised": here, "subgoal": j, "searched": nodes.tolist(), "distances": d.round(2).tolist(), "subgoal_distance": round(d_j, 2)})
        return j, self.graph.images[j]

    def __call__(self, state, obs) -> np.ndarray:
        """The goal-provider hook of navwm.eval.rollout: the subgoal image of this decision."""
        return self.subgoal(obs)[1]


def topological_rollout(data, predictor, rollout_config=None, topo_config: TopoConfig | None = None) -> dict:
    """Run one episode (navwm.eval.rollout.EpisodeData with recorded frames) in the topological mode
    -> the rollout summary plus "goal_mode": "topological", the graph size and the navigator's log."""
    from navwm.eval.rollout import start_rollout, step, summarize

    if data.recorded_frames is None:
        raise TopologicalError(f"episode {data.id}: the topological mode needs the recorded frames of the route")
    cfg = topo_config or TopoConfig()
    nav = TopologicalNavigator(build_graph(data.recorded_frames, predictor, cfg.every, data.gt_poses), predictor, cfg)
    st = start_rollout(data, predictor, rollout_config, goal_provider=nav)
    while not st.done:
        step(st)
    out = summarize(st)
    out.update(goal_mode="topological", graph_nodes=len(nav.graph), topo={"every": cfg.every, "radius": cfg.radius, "lookahead": cfg.lookahead,
                                                                          "reached_steps": cfg.reached_steps}, subgoals=nav.log)  # fmt: skip
    return out
