"""The goal head (issue 14): targets in closed form, trained only on shown goals, optional in configs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from navwm.model.config import preset
from navwm.model.navwm import GOAL_LOG_SCALE, NavWM, goal_targets
from navwm.train.data import SyntheticLatentSource


def _tiny(goal_head: bool) -> NavWM:
    cfg = preset("tiny")
    torch.manual_seed(0)
    return NavWM(dataclasses.replace(cfg, trajectory=dataclasses.replace(cfg.trajectory, goal_head=goal_head)))


def test_goal_targets_closed_form():
    pose = torch.tensor([[4.0, -12.0, math.pi / 2], [0.0, 0.0, 0.0]])
    t = goal_targets(pose, torch.tensor([8, 0]))
    want0 = [math.log1p(4.0 / GOAL_LOG_SCALE), -math.log1p(12.0 / GOAL_LOG_SCALE), 0.0, 1.0, math.log1p(8.0)]
    assert torch.allclose(t[0], torch.tensor(want0), atol=1e-6)
    assert torch.allclose(t[1], torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]), atol=1e-6)


def test_goal_head_learns_only_from_shown_goals_and_is_off_by_default():
    src = SyntheticLatentSource(preset("tiny"), 8)
    batch = src.batch(np.arange(8), 0)
    plain = _tiny(False)
    assert plain.goal_head is None and "goal" not in plain.uncertainty.tasks
    _, logs = plain.loss(batch, 1)
    assert "goal" not in logs
    m = _tiny(True)
    batch["goal_mask"][:] = False
    _, logs = m.loss(batch, 1)
    assert logs["goal"] > 0
    # Moving a masked sample's goal pose changes nothing; moving a shown one changes the loss.
    batch["goal_mask"][0] = True
    _, a = m.loss(batch, 1)
    batch["goal_pose"][0] += 50.0
    _, b = m.loss(batch, 1)
    assert a["goal"] == b["goal"]
    batch["goal_pose"][1] += 50.0
    _, c = m.loss(batch, 1)
    assert c["goal"] > b["goal"]
    # All goals masked: no goal loss, but the head stays in the graph (DDP reduces the same parameters).
    batch["goal_mask"][:] = True
    total, logs = m.loss(batch, 1)
    assert "goal" not in logs
    total.backward()
    assert all(p.grad is not None for p in m.goal_head.parameters())


def test_goal_head_checkpoint_round_trip(tmp_path):
    m = _tiny(True)
    m2 = NavWM.from_pretrained(m.save_pretrained(tmp_path / "ck"))
    assert m2.goal_head is not None and m2.config.trajectory.goal_head
    for (k, v), (k2, v2) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)


def test_early_goal_fusion_makes_goal_tokens_depend_on_both_frames():
    cfg = preset("tiny")
    torch.manual_seed(0)
    m = NavWM(dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, goal_fusion="early"))).eval()
    src = SyntheticLatentSource(cfg, 2)
    b = src.batch(np.arange(2), 0)
    with torch.no_grad():
        a = m.encode(b["context"], b["obs"], b["goal"]).pooled
        other_goal = m.encode(b["context"], b["obs"], b["goal"].flip(0)).pooled
        masked = m.encode(b["context"], b["obs"], None).pooled
        masked2 = m.encode(b["context"], b["obs"], None).pooled
    assert not torch.allclose(a, other_goal) and not torch.allclose(a, masked)
    assert torch.equal(masked, masked2)
    with pytest.raises(ValueError, match="goal_fusion"):
        dataclasses.replace(cfg.backbone, goal_fusion="middle")
