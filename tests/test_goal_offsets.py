"""Training goal offsets cover the rollout episodes (issue 14): the range lives in the model config
(default N..64 frames), old checkpoints read back with the range they were trained with (N..20)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from navwm.constants import GOAL_OFFSET_MAX, LEGACY_GOAL_OFFSET_MAX
from navwm.data.dataset import NavSampleDataset
from navwm.data.gnm import write_data_config, write_splits, write_trajectory
from navwm.eval.episodes import EpisodeSpec
from navwm.model.config import FrameConfig, NavWMConfig, preset

T = 120


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("goals")
    rng = np.random.default_rng(0)
    yaw = np.cumsum(rng.uniform(-0.1, 0.1, T))
    pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
    write_trajectory(r, "navwm_a", "long", rng.integers(0, 256, (T, 8, 8, 3)).astype(np.uint8), pos, yaw)
    write_splits(r, "navwm_a", ["long"], [])
    write_data_config(r, {"navwm_a": {"metric_waypoint_spacing": 0.25}})
    return r


def offsets(ds: NavSampleDataset, epochs: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(g - t, frames left after t) of every sample of `epochs` epochs."""
    out, left = [], []
    for e in range(epochs):
        for i in range(len(ds)):
            k, t, g, _ = ds.plan(i, e)
            out.append(g - t)
            left.append(len(ds.trajectories[k]) - 1 - t)
    return np.asarray(out), np.asarray(left)


def test_default_goals_cover_the_episode_range(root):
    ds = NavSampleDataset(root, "train", context=4, horizon=4)
    off, left = offsets(ds)
    assert ds.cfg.goal_offset == (4, GOAL_OFFSET_MAX) and GOAL_OFFSET_MAX >= 64
    assert off.min() >= 4 and off.max() == GOAL_OFFSET_MAX and (off <= left).all()  # clipped to the end
    # Where the trajectory leaves room, the offsets spread over the whole episode range (20-60).
    room = left >= GOAL_OFFSET_MAX
    spec = EpisodeSpec()
    assert np.mean(off[room] > spec.max_len) > 0.02 and np.mean(off[room] < spec.min_len) > 0.1
    assert abs(np.mean(off[room]) - (4 + GOAL_OFFSET_MAX) / 2) < 3.0  # uniform over [4, 64]


def test_config_range_reaches_the_dataset(root):
    cfg = dataclasses.replace(preset("tiny").frames, goal_offset_max=10)
    ds = NavSampleDataset(root, "train", context=cfg.context, horizon=cfg.horizon, goal_offset=cfg.goal_offset)
    off, _ = offsets(ds, 1)
    assert off.min() >= cfg.horizon and off.max() == 10


def test_presets_default_and_legacy_configs():
    for name in ("tiny", "default"):
        cfg = preset(name)
        assert cfg.frames.goal_offset == (cfg.frames.horizon, GOAL_OFFSET_MAX)
        assert NavWMConfig.from_dict(json.loads(cfg.to_json())) == cfg  # the range travels in config.json
    # A config.json written before the field existed: that model was trained with goals up to 20 ahead.
    old = preset("default").to_dict()
    for k in ("goal_offset_min", "goal_offset_max"):
        del old["frames"][k]
    assert NavWMConfig.from_dict(old).frames.goal_offset == (4, LEGACY_GOAL_OFFSET_MAX)
    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "navwm" / "config.json"
    if shipped.is_file():
        d = json.loads(shipped.read_text())
        if "goal_offset_max" not in d["frames"]:  # trained before issue 14
            assert NavWMConfig.from_dict(d, str(shipped)).frames.goal_offset == (d["frames"]["horizon"], LEGACY_GOAL_OFFSET_MAX)


def test_bad_goal_range_is_refused():
    with pytest.raises(ValueError, match="goal_offset_max"):
        FrameConfig(horizon=4, goal_offset_max=3)
    with pytest.raises(ValueError, match="goal_offset_min"):
        FrameConfig(goal_offset_min=-1)
    assert FrameConfig(horizon=4, goal_offset_min=6, goal_offset_max=6).goal_offset == (6, 6)


def test_near_goal_share_draws_near_goals_and_leaves_the_uniform_stream_alone(tmp_path):
    """FrameConfig.goal_near_share (issue 14): that share of goals within goal_near_max frames; 0 keeps
    exactly the draws of before."""
    from navwm.data import generate as gen
    from navwm.data.dataset import NavSampleDataset
    from navwm.data.spec import parse_spec

    spec = {"version": 1, "global_seed": 3, "image": {"width": 16, "height": 16, "hfov_deg": 90.0}, "driver": {"max_steps": 60},
            "families": {"office": {"role": "seen", "train_seeds": [0], "test_seeds": [5], "routes_per_scene": 1}}}  # fmt: skip
    gen.generate(parse_spec(spec), tmp_path / "d", progress=False)
    kw = dict(context=2, horizon=4, goal_offset=(4, 40), seed=1)
    plain = NavSampleDataset(tmp_path / "d", "train", **kw)
    zero = NavSampleDataset(tmp_path / "d", "train", goal_near=(0.0, 12), **kw)
    near = NavSampleDataset(tmp_path / "d", "train", goal_near=(1.0, 8), **kw)
    assert len(plain) > 10
    assert [plain.plan(i, 0) for i in range(len(plain))] == [zero.plan(i, 0) for i in range(len(zero))]
    offs = [near.plan(i, 0)[2] - near.plan(i, 0)[1] for i in range(len(near))]
    assert all(4 <= o <= 8 for o in offs)
    half = NavSampleDataset(tmp_path / "d", "train", goal_near=(0.5, 8), **kw)
    far = [half.plan(i, 0)[2] - half.plan(i, 0)[1] > 8 for i in range(len(half))]
    assert 0 < sum(far) < len(far)
