"""Tests for navwm.model.depth_refiner and its trainer: shapes, the sky, checkpoints, learning, wiring."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navwm.model.depth_refiner import DepthRefiner, DepthRefinerConfig, DepthRefinerError, inverse_depth, refiner_loss


def _coarse(b=2, r=8):
    d = torch.full((b, r, r), 4.0)
    d[:, :2] = math.inf  # sky rows
    return d


def test_untrained_refiner_returns_the_upsampled_coarse_map_and_never_nan():
    cfg = DepthRefinerConfig(image_size=16, coarse_size=8, channels=8, blocks=2)
    net = DepthRefiner(cfg)
    d = _coarse()
    out = net.refine(torch.rand(2, 3, 16, 16), d)
    assert out.shape == (2, 16, 16)
    assert bool(torch.isposinf(out[:, :4]).all())  # the coarse sky, nearest up-sampled
    torch.testing.assert_close(out[:, 5:], torch.full((2, 11, 16), 4.0))
    bad = d.clone()
    bad[0, 4, 4], bad[1, 5, 5], bad[1, 6, 6] = math.nan, 0.0, -2.0
    out = net.refine(torch.rand(2, 3, 16, 16), bad)
    assert bool((torch.isposinf(out) | (torch.isfinite(out) & (out > 0))).all())  # no NaN, no <= 0
    with pytest.raises(ValueError, match="need image"):
        net.refine(torch.rand(2, 3, 16, 16), torch.ones(2, 16, 16))
    with pytest.raises(ValueError, match="whole multiple"):
        net(torch.rand(1, 3, 12, 12), torch.ones(1, 8, 8))
    with pytest.raises(ValueError, match="whole multiple"):
        DepthRefinerConfig(image_size=64, coarse_size=24)


def test_loss_is_zero_at_the_target_and_learning_recovers_a_silhouette_the_coarse_map_misses():
    """A bar 1 pixel wide at 1 m before a wall at 5 m, visible in the frame's colours but lost in the
    2x coarser map: a few hundred steps of the refiner put it back (inverse-depth error down by half)."""
    g = torch.Generator().manual_seed(0)
    target = torch.full((1, 16, 16), 1 / 5.0)  # a wall
    loss0, parts = refiner_loss(target.clone(), torch.full_like(target, -10.0), target)
    assert parts["inv_l1"] == 0.0 and parts["grad_l1"] == 0.0 and float(loss0) < 1e-3

    def sample(n):
        img = torch.full((n, 3, 16, 16), 0.8)
        q = torch.full((n, 16, 16), 0.2)
        cols = torch.randint(1, 15, (n,), generator=g)
        for i, c in enumerate(cols.tolist()):
            img[i, :, :, c] = 0.1
            q[i, :, c] = 1.0
        coarse = torch.nn.functional.avg_pool2d(q[:, None], 2)[:, 0]  # the bar smeared over two cells
        return img, coarse, q

    torch.manual_seed(0)
    net = DepthRefiner(DepthRefinerConfig(image_size=16, coarse_size=8, channels=16, blocks=2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    vi, vc, vq = sample(32)
    with torch.no_grad():
        err0 = float((net(vi, vc)[0] - vq).abs().mean())
    for _ in range(300):
        x, c, t = sample(16)
        q, logit = net(x, c)
        loss, _ = refiner_loss(q, logit, t)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        err = float((net(vi, vc)[0] - vq).abs().mean())
    assert err < 0.5 * err0, (err, err0)


def test_refiner_folder_round_trips_and_bad_folders_name_the_file(tmp_path):
    net = DepthRefiner(DepthRefinerConfig(image_size=16, coarse_size=8, channels=8, blocks=1))
    torch.nn.init.normal_(net.out.weight, std=0.01)
    folder = net.save_pretrained(tmp_path / "depth_refiner", metrics={"val": {"absrel": 0.1}})
    back = DepthRefiner.from_pretrained(folder)
    x, c = torch.rand(1, 3, 16, 16), torch.rand(1, 8, 8) + 0.1
    torch.testing.assert_close(back(x, c)[0], net(x, c)[0])
    with pytest.raises(DepthRefinerError, match="does not exist"):
        DepthRefiner.from_pretrained(tmp_path / "nowhere")
    (folder / "config.json").write_text('{"type": "navwm-critic", "version": 1}')
    with pytest.raises(DepthRefinerError, match="not a depth-refiner config"):
        DepthRefiner.from_pretrained(folder)


def test_inverse_depth_reads_sky_and_invalid_as_zero():
    d = torch.tensor([2.0, math.inf, math.nan, 0.0, -1.0])
    torch.testing.assert_close(inverse_depth(d), torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0]))


def test_navwm_warps_by_the_attached_refiners_depth():
    from navwm.model.config import preset
    from navwm.model.navwm import NavWM
    from navwm.train.data import SyntheticLatentSource

    torch.manual_seed(0)
    model = NavWM(preset("tiny")).eval()
    cfg = model.config
    s, r = cfg.frames.image_size, cfg.reasoning_size
    batch = SyntheticLatentSource(cfg, 16, seed=1).batch(np.arange(2), 0)
    enc = model.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"], obs_image=batch["obs_image"])
    assert enc.warp_depth is None
    with pytest.raises(ValueError, match="depth refiner maps"):
        model.attach_depth_refiner(DepthRefiner(DepthRefinerConfig(image_size=2 * s, coarse_size=r)))
    ref = DepthRefiner(DepthRefinerConfig(image_size=s, coarse_size=r, channels=8, blocks=1))
    model.attach_depth_refiner(ref)
    assert "_depth_refiner" not in dict(model.named_modules()) and not any(k.startswith("_depth") for k in model.state_dict())
    with torch.no_grad():
        enc = model.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"], obs_image=batch["obs_image"])
        assert enc.warp_depth.shape == (2, s, s) and enc.select(torch.tensor([1])).warp_depth.shape == (1, s, s)
        seen = []
        real = model.prior

        def spy(image, depth, rel):
            seen.append(depth.shape)
            return real(image, depth, rel)

        model.prior = spy
        model.imagine(enc.select(torch.tensor([0])), torch.zeros(1, 2, cfg.frames.horizon, 3), 0.25)
    assert seen and seen[0][-2:] == (s, s)
    model.attach_depth_refiner(None)
    assert model.depth_refiner is None


def test_trainer_cache_is_reused_only_for_its_own_settings_and_bad_folders_are_one_line(tmp_path, capsys):
    from navwm.train.depth_refiner import _cache, main

    made = []

    def make():
        made.append(1)
        return {"rgb": np.zeros((1, 3, 4, 4), np.uint8), "coarse": np.ones((1, 2, 2), np.float32), "rec": np.ones((1, 4, 4), np.float32)}

    meta = {"ckpt": "a", "data": "d", "split": "train", "count": 1, "seed": 0}
    first = _cache(tmp_path / "c.npz", meta, make)
    again = _cache(tmp_path / "c.npz", dict(meta), make)
    assert len(made) == 1 and sorted(again) == sorted(first) == ["coarse", "rec", "rgb"]
    with pytest.raises(ValueError, match="c.npz was made for"):
        _cache(tmp_path / "c.npz", {**meta, "count": 2}, make)
    with pytest.raises(SystemExit) as e:
        main(["--ckpt", str(tmp_path / "nowhere"), "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    assert e.value.code == 2 and "nowhere" in capsys.readouterr().err
