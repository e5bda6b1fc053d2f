"""navwm.train.vae: the adversarial option of VAE training, save / load, and the CLI flags."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from navwm.model.vae import KLAutoencoder, VAEConfig
from navwm.train import vae as train_vae
from navwm.train.trainer import TrainConfig, Trainer
from navwm.train.vae import AdversarialConfig, FrameSource, VAETrainable, load_vae, save_vae

TINY = VAEConfig(base_channels=8, channel_mults=(1, 2), num_res_blocks=1)


def _frames(n=8, hw=32, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, hw, hw, 3), dtype=np.uint8)


def _batch(seed=0):
    return {"images": torch.from_numpy(_frames(4)).permute(0, 3, 1, 2).float() / 255.0, "seed": torch.tensor(seed)}


def test_players_are_separated_in_the_graph():
    torch.manual_seed(0)
    t = VAETrainable(KLAutoencoder(TINY), AdversarialConfig(weight=0.5, start=0, channels=8)).train()
    loss, logs = t(_batch())
    assert {"adv_g", "adv_d", "adv_lambda"} <= set(logs) and logs["adv_lambda"] >= 0.0
    loss.backward()
    assert all(p.grad is not None for p in t.disc.parameters()) and all(p.grad is not None for p in t.vae.parameters())
    # The discriminator's gradient is that of its hinge loss alone (no generator term reaches it) ...
    t2 = VAETrainable(KLAutoencoder(TINY), AdversarialConfig(weight=0.5, start=0, channels=8))
    t2.load_state_dict({k: v for k, v in t.state_dict().items() if k != "step"}, strict=False)
    t2.train()
    _, x_hat = t2.vae.loss_and_reconstruction(_batch()["images"], generator=torch.Generator().manual_seed(0))
    from navwm.model.vae import hinge_d_loss

    x = _batch()["images"]
    d_grads = torch.autograd.grad(hinge_d_loss(t2.disc(x), t2.disc(x_hat.detach())), list(t2.disc.parameters()))
    for p, g in zip(t.disc.parameters(), d_grads):
        torch.testing.assert_close(p.grad, g, atol=1e-6, rtol=1e-5)
    # ... and before `start` there is no adversarial term at all.
    late = VAETrainable(KLAutoencoder(TINY), AdversarialConfig(weight=0.5, start=5, channels=8)).train()
    loss, logs = late(_batch())
    assert "adv_g" not in logs and int(late.step) == 1
    loss.backward()
    assert all(p.grad is None for p in late.disc.parameters())


def test_two_adversarial_steps_train_save_and_load(tmp_path):
    torch.manual_seed(0)
    cfg = VAEConfig(base_channels=8, channel_mults=(1, 2), lap_weight=1.0, decoder_channels=12, decoder_res_blocks=2)
    model = VAETrainable(KLAutoencoder(cfg), AdversarialConfig(weight=0.1, start=1, channels=8))
    tc = TrainConfig(run_dir=str(tmp_path / "run"), steps=2, batch_size=4, lr=1e-3, ckpt_every=1, log_every=1, ema_decay=0.99)
    out = Trainer(model, FrameSource(_frames()), tc).fit()
    assert out is not None and int(model.step) == 2
    info = json.loads((out / "train_info.json").read_text())
    assert info["adversarial"] == {"weight": 0.1, "start": 1, "adaptive": True, "channels": 8, "layers": 2}
    vae = load_vae(out)
    assert vae.config == cfg
    # The export holds the autoencoder only (no discriminator) and loads strictly.
    assert vae.state_dict().keys() == KLAutoencoder(cfg).state_dict().keys()
    # Resuming restores the step counter that gates the adversarial term.
    resumed = VAETrainable(KLAutoencoder(cfg), AdversarialConfig(weight=0.1, start=1, channels=8))
    Trainer(resumed, FrameSource(_frames()), tc)
    assert int(resumed.step) == 2


def test_checkpoints_written_before_the_options_load(tmp_path):
    torch.manual_seed(0)
    vae = KLAutoencoder(TINY)
    out = save_vae(vae, tmp_path / "old")
    d = json.loads((out / "config.json").read_text())
    for k in ("lap_weight", "lap_levels", "decoder_channels", "decoder_res_blocks"):
        d.pop(k)  # a config.json of the earlier format
    (out / "config.json").write_text(json.dumps(d))
    back = load_vae(out)
    for k, v in vae.state_dict().items():
        torch.testing.assert_close(back.state_dict()[k], v, atol=0.0, rtol=0.0)


def test_cli_flags_reach_the_config(tmp_path, monkeypatch):
    monkeypatch.setattr(train_vae, "load_split_frames", lambda root, split, size: _frames(8, size))
    args = ["--data", "unused", "--out", str(tmp_path / "v"), "--preset", "tiny", "--steps", "2", "--batch", "4",
            "--lap-weight", "0.5", "--decoder-channels", "12", "--adv-weight", "0.1", "--adv-start", "1", "--adv-fixed",
            "--disc-channels", "8"]  # fmt: skip
    assert train_vae.main(args) == 0
    final = tmp_path / "v" / "final"
    vae = load_vae(final)
    assert vae.config.lap_weight == 0.5 and vae.config.decoder_channels == 12 and vae.config.scaling_factor != 1.0
    assert json.loads((final / "train_info.json").read_text())["adversarial"]["adaptive"] is False
    with pytest.raises(SystemExit):
        train_vae.main(["--data", "unused", "--out", str(tmp_path / "w"), "--preset", "tiny", "--steps", "2", "--adv-weight", "-1"])


def test_compile_wraps_the_forward_and_keeps_the_weights(tmp_path):
    """TrainConfig.compile (navwm-train --compile): the step calls a torch.compile wrapper of the same
    module, so checkpoints keep their keys; compiling itself (minutes) is left to bench/train_step.py."""
    torch.manual_seed(0)
    model = VAETrainable(KLAutoencoder(VAEConfig(base_channels=8, channel_mults=(1, 2))), AdversarialConfig(weight=0.0))
    tc = TrainConfig(run_dir=str(tmp_path / "run"), steps=2, batch_size=4, lr=1e-3, ckpt_every=1, log_every=1, compile=True)
    tr = Trainer(model, FrameSource(_frames()), tc)
    assert isinstance(tr.forward, torch._dynamo.eval_frame.OptimizedModule) and tr.forward._orig_mod is model
    assert Trainer(model, FrameSource(_frames()), TrainConfig(run_dir=str(tmp_path / "run2"), steps=2, batch_size=4)).forward is model


def test_a_vae_exported_before_its_scaling_is_calibrated_is_refused(tmp_path):
    """navwm-train-vae writes final/ when training ends and again with the calibrated scaling factor;
    a reader in between (a chained job watching for model.safetensors) must not encode latents at
    scale 1.0: the latent cache refuses such a folder by name (found in December 2026)."""
    from navwm.train.latents import CacheError, build_latent_cache

    torch.manual_seed(0)
    tc = TrainConfig(run_dir=str(tmp_path / "run"), steps=1, batch_size=4, lr=1e-3, ckpt_every=1, log_every=1, ema_decay=0.99)
    out = Trainer(VAETrainable(KLAutoencoder(TINY)), FrameSource(_frames()), tc).fit()  # the trainer's export alone
    with pytest.raises(ValueError, match="calibrated"):
        train_vae.check_calibrated(out)
    with pytest.raises(CacheError, match=f"{out}.*rerun the same navwm-train-vae"):
        build_latent_cache(tmp_path / "no-data", out, tmp_path / "cache", 8, 32)
    info = json.loads((out / "train_info.json").read_text())
    (out / "train_info.json").write_text(json.dumps({**info, "scaling_factor": 0.5}))
    train_vae.check_calibrated(out)  # calibrated: accepted
    train_vae.check_calibrated(tmp_path)  # a folder without train_info.json (older exports): accepted
