"""NavWM assembly, losses (eqs. 1, 3-6, 8), anchors and the checkpoint format (tiny preset, CPU)."""

import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from navwm.model.config import NavWMConfig, ReasoningConfig, TrajectoryConfig, preset
from navwm.model.heads import build_anchor_codebook
from navwm.model.losses import UncertaintyWeighting, anchor_loss, match_anchors, scale_invariant_log_loss
from navwm.model.navwm import CheckpointError, NavWM, count_parameters
from navwm.train.data import SyntheticLatentSource


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return NavWM(preset("tiny"))


def _batch(cfg, n=4, epoch=0):
    return SyntheticLatentSource(cfg, 16, seed=1).batch(np.arange(n), epoch)


def test_tiny_forward_backward_reaches_every_trainable_part(tiny):
    tiny.zero_grad()
    loss, logs = tiny(_batch(tiny.config), stage=1)
    assert torch.isfinite(loss)
    loss.backward()
    for part in ("tokenizer", "backbone", "pool", "reasoning", "trajectory", "world_model", "uncertainty"):
        grads = [p.grad for n, p in tiny.named_parameters() if n.startswith(part + ".") and p.requires_grad]
        assert grads and any(g is not None and g.abs().sum() > 0 for g in grads), part
    assert all(p.grad is None for p in tiny.vae.parameters())  # the VAE stays frozen
    assert {"visual", "action", "reason", "log_var/visual"} <= set(logs)


def test_stage2_leaves_backbone_without_gradient(tiny):
    tiny.zero_grad()
    loss, logs = tiny(_batch(tiny.config), stage=2)
    loss.backward()
    assert set(k for k in ("visual", "action", "reason") if k in logs) == {"visual"}
    assert all(p.grad is None for p in tiny.backbone.parameters())
    assert any(p.grad is not None for p in tiny.world_model.parameters())


def test_scale_invariant_loss_hand_computation_and_invariance():
    pred = torch.tensor([[1.0, 2.0], [4.0, 1.0]])
    tgt = torch.tensor([[1.0, 1.0], [2.0, 0.0]])  # the 0 is an invalid pixel
    g = torch.log(torch.tensor([1.0, 2.0, 2.0]))  # log pred - log target on the 3 valid pixels
    expected = (g**2).sum() / 3 - 0.5 * g.sum() ** 2 / 9
    torch.testing.assert_close(scale_invariant_log_loss(pred, tgt, lam=0.5), expected, rtol=1e-6, atol=1e-7)
    # lambda = 1: a global scale of the prediction changes nothing; lambda = 0.5 it does.
    a = scale_invariant_log_loss(pred, tgt, lam=1.0)
    torch.testing.assert_close(scale_invariant_log_loss(pred * 7.3, tgt, lam=1.0), a, rtol=1e-5, atol=1e-6)
    assert scale_invariant_log_loss(pred * 7.3, tgt, lam=0.5) > scale_invariant_log_loss(pred, tgt, lam=0.5)
    # Perfect prediction up to scale with lambda=1 is zero loss.
    torch.testing.assert_close(scale_invariant_log_loss(tgt.clamp_min(1) * 3, tgt.clamp_min(1), lam=1.0), torch.tensor(0.0), atol=1e-6, rtol=0)


def test_anchor_matching_picks_nearest_and_loss_targets_offset():
    anchors = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [2.0, -3.0]])
    targets = torch.tensor([[3.5, 0.4], [3.9, 2.0], [1.9, -2.5], [-0.5, 0.1]])
    assert match_anchors(anchors, targets).tolist() == [1, 2, 3, 0]
    logits = torch.full((4, 4), -20.0)
    logits[torch.arange(4), torch.tensor([1, 2, 3, 0])] = 20.0
    offsets = torch.zeros(4, 4, 2)
    offsets[torch.arange(4), torch.tensor([1, 2, 3, 0])] = targets - anchors[torch.tensor([1, 2, 3, 0])]
    loss, k = anchor_loss(logits, offsets, anchors, targets)
    assert k.tolist() == [1, 2, 3, 0]
    assert float(loss) < 1e-6  # right anchor, exact offset


def test_uncertainty_weighting_formula():
    uw = UncertaintyWeighting(("visual", "action"))
    with torch.no_grad():
        uw.log_vars.copy_(torch.tensor([0.5, -1.0]))
    out = uw({"visual": torch.tensor(2.0), "action": torch.tensor(3.0)})
    expected = 0.5 * math.exp(-0.5) * 2 + 0.25 + 0.5 * math.exp(1.0) * 3 - 0.5
    assert abs(float(out) - expected) < 1e-6
    with pytest.raises(ValueError):
        UncertaintyWeighting(("a", "a"))


def test_anchor_codebook_kmeans_then_fps_covers_modes():
    rng = np.random.default_rng(0)
    modes = np.array([[4.0, 0.0], [3.0, 2.5], [3.0, -2.5], [1.0, 3.5]])
    pts = np.concatenate([m + 0.1 * rng.standard_normal((200 if i == 0 else 20, 2)) for i, m in enumerate(modes)])
    a = build_anchor_codebook(pts, 4, seed=0)
    assert a.shape == (4, 2)
    # Every mode, even the rare ones, gets an anchor close to it.
    assert np.linalg.norm(modes[:, None] - a[None], axis=-1).min(1).max() < 0.5
    with pytest.raises(ValueError, match="at least"):
        build_anchor_codebook(pts[:3], 4)


def test_save_load_round_trip_is_exact(tmp_path, tiny):
    tiny.set_anchors(np.arange(8, dtype=np.float32).reshape(4, 2))
    path = tiny.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in path.iterdir()) == ["anchors.json", "config.json", "model.safetensors", "normalization.json"]
    back = NavWM.from_pretrained(path)
    assert back.config == tiny.config
    b = _batch(tiny.config)
    tiny.eval()
    with torch.no_grad():
        e1 = tiny.encode(b["context"], b["obs"], b["goal"], b["goal_mask"])
        e2 = back.encode(b["context"], b["obs"], b["goal"], b["goal_mask"])
        torch.testing.assert_close(e1.pooled, e2.pooled, rtol=0, atol=0)
        p1, p2 = tiny.propose(e1), back.propose(e2)
        torch.testing.assert_close(p1["waypoints"], p2["waypoints"], rtol=0, atol=0)
        z1 = tiny.imagine(e1, p1["waypoints"], 0.25, generator=torch.Generator().manual_seed(3))
        z2 = back.imagine(e2, p2["waypoints"], 0.25, generator=torch.Generator().manual_seed(3))
        torch.testing.assert_close(z1, z2, rtol=0, atol=0)
    assert json.loads((path / "anchors.json").read_text())["anchors_spacing_units"][3] == [6.0, 7.0]


def test_load_errors_are_clear(tmp_path, tiny):
    path = tiny.save_pretrained(tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="does not exist"):
        NavWM.from_pretrained(tmp_path / "nope")
    state = load_file(str(path / "model.safetensors"))
    key = next(k for k in state if k.startswith("backbone."))
    bad = dict(state)
    bad[key] = torch.zeros(3, 3)
    save_file(bad, str(path / "model.safetensors"))
    with pytest.raises(CheckpointError, match="wrong shapes.*" + key.replace(".", r"\.")):
        NavWM.from_pretrained(path)
    del bad[key]
    save_file(bad, str(path / "model.safetensors"))
    with pytest.raises(CheckpointError, match="missing keys"):
        NavWM.from_pretrained(path)
    cfg = json.loads((path / "config.json").read_text())
    cfg["type"] = "something-else"
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="not a NavWM config"):
        NavWM.from_pretrained(path)


def test_config_validation_and_json_round_trip():
    cfg = preset("tiny")
    assert NavWMConfig.from_dict(json.loads(cfg.to_json())) == cfg
    with pytest.raises(ValueError, match="semantic_mode"):
        ReasoningConfig(semantic_mode="bogus")
    with pytest.raises(ValueError, match="trajectory head"):
        TrajectoryConfig(head="bogus")
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")


def test_ablation_configs_build_and_train():
    for over in ({"reasoning": ReasoningConfig(enabled=False)}, {"trajectory": TrajectoryConfig(enabled=False, num_anchors=4, hidden=32)}):
        cfg = preset("tiny", **over)
        m = NavWM(cfg)
        loss, logs = m(_batch(cfg))
        loss.backward()
        assert torch.isfinite(loss)


def test_paper_preset_builds_on_meta_device():
    with torch.device("meta"):
        model = NavWM(preset("paper"))
    total = count_parameters(model)["total"]
    assert 1.2e9 < total < 1.8e9, total


def test_half_precision_export_loads_back_close(tmp_path, tiny):
    from navwm.train.cli import export_main

    src = tiny.save_pretrained(tmp_path / "full", extra={"final_losses": {"total": 1.0}})
    assert export_main([str(src), str(tmp_path / "half"), "--half"]) == 0
    full, half = (tmp_path / "full" / "model.safetensors").stat().st_size, (tmp_path / "half" / "model.safetensors").stat().st_size
    assert half < 0.6 * full
    back = NavWM.from_pretrained(tmp_path / "half")
    for (k, a), b in zip(tiny.state_dict().items(), back.state_dict().values()):
        assert b.dtype == a.dtype, k
        torch.testing.assert_close(b, a, rtol=1e-3, atol=1e-3)
    assert json.loads((tmp_path / "half" / "normalization.json").read_text())["final_losses"] == {"total": 1.0}


def _intent_ce_after_training(embedding: bool) -> float:
    """Intent cross-entropy after 300 AdamW steps on features that carry no information (the
    default preset's head sizes, the default run's anchor codebook and target distribution)."""
    from navwm.model.heads import AnchorTrajectoryHead

    torch.manual_seed(0)
    head = AnchorTrajectoryHead(256, 16, 8, 4, hidden=256, anchor_scale=4.0, anchor_embedding=embedding)
    head.anchors.copy_(torch.tensor([[2.57, -0.15], [5.71, -0.30], [3.62, 1.84], [2.95, -2.29], [4.21, 0.25], [4.18, -1.69], [2.31, 1.88], [4.80, 1.43]]))
    opt = torch.optim.AdamW(head.parameters(), lr=5e-4)
    g = torch.Generator().manual_seed(1)
    for _ in range(300):
        tgt = torch.randn(32, 2, generator=g) * torch.tensor([0.97, 0.6]) + torch.tensor([3.9, 0.0])
        out = head(torch.randn(32, 16, 256, generator=g))
        loss, k = anchor_loss(out["intent_logits"], out["offsets"], head.anchors, tgt)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(torch.nn.functional.cross_entropy(out["intent_logits"].detach(), k))


def test_anchor_embedding_lets_the_intent_head_learn_the_prior():
    """Features that carry no information leave only the prior over anchors to learn. With the
    anchor reaching the intent MLP as 2 raw coordinates beside 256 scene features, it barely moved
    (the default run's intent CE stayed at ln K); the per-anchor embedding fixes that."""
    with_emb, without = _intent_ce_after_training(True), _intent_ce_after_training(False)
    assert with_emb < 0.75 * without and without > 0.95 * math.log(8), (with_emb, without)


def test_geometric_prior_conditions_the_cdit_and_stage2_warps_by_predicted_depth(tiny, monkeypatch):
    """The preset's world model takes the depth-warp prior; stage 1 warps by the recorded depth of
    frame t, stage 2 by world reasoning's prediction (as inference does)."""
    cfg = tiny.config
    assert tiny.has_prior and cfg.world_model.cdit.cond_channels == 2 * cfg.vae.latent_channels + 3
    batch = _batch(cfg)
    seen = []
    real_prior = NavWM.prior

    def spy(self, image, depth, rel):
        seen.append(depth.clone())
        return real_prior(self, image, depth, rel)

    monkeypatch.setattr(NavWM, "prior", spy)
    tiny(batch, stage=1)
    tiny(batch, stage=2)
    r = batch["obs_depth"].shape[-1]
    torch.testing.assert_close(seen[0], batch["obs_depth"])  # recorded (all finite > 0 here)
    with torch.no_grad():
        enc = tiny.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"], obs_image=batch["obs_image"])
    torch.testing.assert_close(seen[1], tiny.predicted_prior_depth(enc.world))
    assert seen[1].shape == (4, r, r)
    # Imagination builds the prior once per frame and returns it on request.
    wp = torch.zeros(1, 3, cfg.frames.horizon, 3)
    lat, prior = tiny.imagine(enc.select(torch.tensor([0])), wp, 0.25, return_prior=True)
    assert lat.shape == (1, 3, cfg.frames.horizon, cfg.vae.latent_channels, cfg.latent_size, cfg.latent_size)
    assert prior.warped.shape == (3 * cfg.frames.horizon, 3, cfg.frames.image_size, cfg.frames.image_size)
    # Zero motion: everything is visible, and the warp is the current frame.
    assert bool((prior.visible == 1).all())
    torch.testing.assert_close(prior.warped[0], enc.obs_image[0], atol=1e-5, rtol=0)  # a bicubic sample at the pixel centres
    with pytest.raises(ValueError, match="needs a geometric prior"):
        tiny.velocity(lat[0, 0, :1], torch.zeros(1), torch.zeros(1, 3), enc.context[:1], enc.obs_latent[:1])


def test_models_without_reasoning_get_the_world_model_without_prior():
    cfg = preset("tiny", reasoning=ReasoningConfig(enabled=False))
    assert cfg.world_model.prior == "none" and cfg.world_model.cdit.cond_channels == cfg.vae.latent_channels
    model = NavWM(cfg)
    loss, _ = model(_batch(cfg), stage=1)
    assert torch.isfinite(loss) and not model.has_prior
    with pytest.raises(ValueError, match="current_frame"):
        NavWMConfig.from_dict({**preset("tiny").to_dict(), "reasoning": {**preset("tiny").to_dict()["reasoning"], "current_frame": False}})


def test_the_prior_resamples_as_its_config_says(tiny, monkeypatch):
    """world_model.resample / resample_tolerance / guided_depth reach the prior's warp (an inference-time
    choice: the same weights, another resampling of the current frame)."""
    import navwm.model.navwm as nm

    seen = []
    real = nm.warp_image

    def spy(*a, **k):
        seen.append((k.get("mode"), k.get("depth_tolerance"), k.get("guided")))
        return real(*a, **k)

    monkeypatch.setattr(nm, "warp_image", spy)
    batch = _batch(tiny.config)
    with torch.no_grad():
        enc = tiny.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"], obs_image=batch["obs_image"])
        wp = torch.tensor([[[[0.5, 0.1, 0.2]] * tiny.config.frames.horizon]])
        _, base = tiny.imagine(enc.select(torch.tensor([0])), wp, 0.25, return_prior=True)
        monkeypatch.setattr(tiny.config.world_model, "resample", "bicubic_depth")  # the fixture is shared: undone after the test
        monkeypatch.setattr(tiny.config.world_model, "guided_depth", True)
        _, aware = tiny.imagine(enc.select(torch.tensor([0])), wp, 0.25, return_prior=True)
    assert seen[0] == ("bicubic", 0.1, False) and seen[-1] == ("bicubic_depth", 0.1, True)
    assert bool(torch.isfinite(aware.warped).all())
    assert base.warped.shape == aware.warped.shape
