"""NavSampleDataset: item contract, index rule, waypoints / actions / goal pose, randomness."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from navwm.data.dataset import NavSampleDataset
from navwm.data.gnm import write_data_config, write_splits, write_trajectory
from navwm.geometry import actions_to_waypoints, future_waypoints, to_local, waypoints_to_actions

SPACING = 0.25
H = W = 16


def _traj(t: int, seed: int):
    rng = np.random.default_rng(seed)
    dyaw = rng.uniform(-0.3, 0.3, t)
    yaw = np.cumsum(dyaw) + 3.0  # crosses +-pi, so yaw wrapping is exercised
    step = rng.uniform(0.15, 0.35, t)
    pos = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], 1), axis=0)
    rgb = rng.integers(0, 256, (t, H, W, 3)).astype(np.uint8)
    depth = rng.uniform(0.5, 20.0, (t, H, W)).astype(np.float32)
    sem = rng.integers(0, 14, (t, H, W)).astype(np.uint8)
    return pos, yaw, rgb, depth, sem


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("gnm")
    lengths = {"a0": 30, "a1": 9, "a2": 8}  # a2 has exactly no valid anchor (T - M - N = 0)
    for i, (name, t) in enumerate(lengths.items()):
        pos, yaw, rgb, depth, sem = _traj(t, i)
        write_trajectory(r, "navwm_a", name, rgb, pos, yaw, depth=depth, semantic=sem, meta={"i": i})
    pos, yaw, rgb, _, _ = _traj(14, 9)
    write_trajectory(r, "navwm_b", "b0", rgb, pos, yaw)  # no depth / semantic
    write_splits(r, "navwm_a", list(lengths), [])
    write_splits(r, "navwm_b", ["b0"], [])
    write_data_config(r, {"navwm_a": {"metric_waypoint_spacing": SPACING}, "navwm_b": {"metric_waypoint_spacing": 0.5}})
    return r


def test_index_rule_and_entries(root):
    ds = NavSampleDataset(root, "train", context=4, horizon=4)
    assert ds.datasets == ["navwm_a", "navwm_b"]
    assert len(ds) == (30 - 8) + (9 - 8) + 0 + (14 - 8)
    for i in range(len(ds)):
        dname, tname, t = ds.entry(i)
        tr = ds.trajectories[ds.traj_index(i)]
        assert tr.name == tname and tr.dataset == dname
        assert t >= 4 and t + 4 < len(tr)
    assert ds.entries[0] == ("navwm_a", "a0", 4)
    assert ds.frame_paths(0)[5].name == "5.jpg"
    assert len(NavSampleDataset(root, "test")) == 0


def test_item_contract(root):
    ds = NavSampleDataset(root, "train", context=4, horizon=4)
    item = ds[3]
    spec = {
        "context": ((4, 3, H, W), torch.float32), "obs": ((3, H, W), torch.float32),
        "goal": ((3, H, W), torch.float32), "goal_mask": ((), torch.bool), "goal_pose": ((3,), torch.float32),
        "future": ((4, 3, H, W), torch.float32), "waypoints": ((4, 3), torch.float32),
        "actions": ((4, 3), torch.float32), "future_depth": ((4, H, W), torch.float32),
        "future_semantic": ((4, H, W), torch.int64), "obs_depth": ((H, W), torch.float32),
        "obs_semantic": ((H, W), torch.int64), "has_depth": ((), torch.bool),
        "has_semantic": ((), torch.bool), "spacing": ((), torch.float32), "dataset_index": ((), torch.int64),
        "traj_index": ((), torch.int64), "t": ((), torch.int64), "goal_t": ((), torch.int64),
    }  # fmt: skip
    assert set(item) == set(spec)
    for k, (shape, dtype) in spec.items():
        assert tuple(item[k].shape) == shape and item[k].dtype == dtype, k
    for k in ("context", "obs", "future"):
        assert 0.0 <= item[k].min() and item[k].max() <= 1.0
    assert bool(item["has_depth"]) and bool(item["has_semantic"])
    # Frames are the right ones: obs == frame t, future[0] == frame t+1, context[-1] == frame t-1.
    t = int(item["t"])
    tr = ds.trajectories[int(item["traj_index"])]
    for key, idx in (("obs", t), ("context", t - 1), ("future", t + 1)):
        ref = torch.from_numpy(ds.gnm.read_frame(tr.frames[idx]).astype(np.float32).transpose(2, 0, 1) / 255.0)
        got = item[key] if key == "obs" else item[key][-1 if key == "context" else 0]
        torch.testing.assert_close(got, ref, atol=0, rtol=0)
    ref_depth = torch.from_numpy(ds.gnm.read_depth(tr.depth[t + 1]))
    torch.testing.assert_close(item["future_depth"][0], ref_depth, atol=0, rtol=0)
    # A dataset without depth / semantics: zeros and IGNORE (255).
    last = ds[len(ds) - 1]
    assert not bool(last["has_depth"]) and torch.all(last["future_depth"] == 0)
    assert torch.all(last["future_semantic"] == 255) and last["spacing"].item() == 0.5


def test_actions_match_poses(root):
    ds = NavSampleDataset(root, "train", context=2, horizon=8)
    for i in range(0, len(ds), 3):
        item = ds[i]
        tr = ds.trajectories[int(item["traj_index"])]
        t, s = int(item["t"]), float(item["spacing"])
        wp = future_waypoints(tr.position, tr.yaw, t, 8, s)
        # From the raw poses, independently of the dataset: step k in the frame of pose t.
        xy, yw = to_local(tr.position[t + 1 : t + 9], tr.yaw[t + 1 : t + 9], tr.position[t], tr.yaw[t])
        torch.testing.assert_close(torch.from_numpy(wp[:, :2]), torch.from_numpy(xy / s), atol=1e-12, rtol=0)
        # float32 storage: 1e-5 absolute tolerance on values of order 1-10.
        torch.testing.assert_close(item["actions"], torch.from_numpy(waypoints_to_actions(wp)).float(), atol=1e-5, rtol=0)
        torch.testing.assert_close(item["waypoints"], torch.from_numpy(wp).float(), atol=1e-5, rtol=0)
        back = actions_to_waypoints(item["actions"].double().numpy())
        torch.testing.assert_close(torch.from_numpy(back), item["waypoints"].double(), atol=1e-5, rtol=0)
        # Goal pose = pose g in the frame of pose t, in spacing units.
        g = int(item["goal_t"])
        gxy, gyaw = to_local(tr.position[g : g + 1], tr.yaw[g : g + 1], tr.position[t], tr.yaw[t])
        want = torch.tensor([gxy[0, 0] / s, gxy[0, 1] / s, gyaw[0]], dtype=torch.float32)
        torch.testing.assert_close(item["goal_pose"], want, atol=1e-5, rtol=0)


def test_goal_sampling_and_mask(root):
    ds = NavSampleDataset(root, "train", goal_offset=(4, 10), goal_mask_prob=0.3, seed=1)
    masks, offsets = [], []
    for epoch in range(4):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            item = ds[i]
            t, g = int(item["t"]), int(item["goal_t"])
            tr = ds.trajectories[int(item["traj_index"])]
            assert 4 <= g - t <= 10 and g < len(tr)
            masks.append(bool(item["goal_mask"]))
            offsets.append(g - t)
            if item["goal_mask"]:
                assert torch.all(item["goal"] == 0)
    rate = np.mean(masks)
    assert 0.18 < rate < 0.42  # 116 draws at p = 0.3: > 3 sigma either side
    assert len(set(offsets)) >= 5
    # Pure function of (seed, epoch, index).
    ds.set_epoch(2)
    a = ds[5]
    ds.set_epoch(0)
    ds.set_epoch(2)
    b = ds[5]
    assert int(a["goal_t"]) == int(b["goal_t"]) and bool(a["goal_mask"]) == bool(b["goal_mask"])
    other = NavSampleDataset(root, "train", goal_offset=(4, 10), goal_mask_prob=0.3, seed=1)
    other.set_epoch(2)
    torch.testing.assert_close(other[5]["goal"], a["goal"], atol=0, rtol=0)


def test_image_size_resizes(root):
    ds = NavSampleDataset(root, "train", datasets=["navwm_a"], image_size=(8, 12))
    item = ds[0]
    assert item["obs"].shape == (3, 8, 12) and item["future_depth"].shape == (4, 8, 12)
    assert item["future_semantic"].shape == (4, 8, 12)
    # Nearest-neighbour for labels: every resized value is one of the stored ones.
    tr = ds.trajectories[0]
    stored = set(np.unique(ds.gnm.read_semantic(tr.semantic[int(item["t"]) + 1])).tolist())
    assert set(item["future_semantic"][0].unique().tolist()) <= stored


def test_bad_arguments(root):
    with pytest.raises(ValueError, match="horizon"):
        NavSampleDataset(root, "train", horizon=0)
    with pytest.raises(ValueError, match="goal_offset"):
        NavSampleDataset(root, "train", goal_offset=(5, 2))
    with pytest.raises(Exception, match="navwm_zzz"):
        NavSampleDataset(root, "train", datasets=["navwm_zzz"])


def test_plan_matches_items(root):
    """`plan` (used by the latent cache) reproduces exactly the draws behind `__getitem__`."""
    ds = NavSampleDataset(root, "train", goal_mask_prob=0.5, seed=3)
    ds.set_epoch(1)
    for i in range(0, len(ds), 4):
        k, t, g, masked = ds.plan(i, epoch=1)
        item = ds[i]
        assert (k, t, g, masked) == (int(item["traj_index"]), int(item["t"]), int(item["goal_t"]), bool(item["goal_mask"]))
        assert ds.location(i) == (k, t) and ds.dataset_of(k) == int(item["dataset_index"])
    with pytest.raises(IndexError):
        ds.plan(len(ds))
