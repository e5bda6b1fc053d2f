"""Tests for navwm.model.frame_refiner and its trainer: identity at start, bad input, checkpoints,
learning where the edges are, the added-energy split, wiring into the shown frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navwm.model.frame_refiner import FrameRefiner, FrameRefinerConfig, FrameRefinerError, frame_refiner_loss, refiner_inputs


def _tiny_predictor():
    from navwm.inference import Predictor
    from navwm.model.config import preset
    from navwm.model.navwm import NavWM

    torch.manual_seed(0)
    model = NavWM(preset("tiny")).eval()
    model.set_anchors(np.array([[2.0, 0.0], [1.5, 1.0], [1.5, -1.0], [1.0, 0.0]], np.float32))
    return Predictor(model)


def _inputs(p=3, s=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    shown = torch.rand(p, 3, s, s, generator=g)
    vis = (torch.rand(p, 1, s, s, generator=g) > 0.2).float()
    depth = torch.where(vis > 0, torch.rand(p, 1, s, s, generator=g) * 5 + 0.5, torch.zeros(p, 1, s, s))
    depth[:, :, :2] = math.inf  # sky rows
    return shown, vis, depth


def test_untrained_refiner_returns_the_shown_frame_and_bad_input_is_named():
    net = FrameRefiner(FrameRefinerConfig(image_size=16, channels=8, blocks=2))
    shown, vis, depth = _inputs()
    torch.testing.assert_close(net.refine(shown, vis, depth), shown)
    x = refiner_inputs(shown, vis, depth)
    assert x.shape == (3, 6, 16, 16) and bool(torch.isfinite(x).all())  # sky and holes: inverse depth 0
    assert float(x[:, 4, :2].abs().max()) == 0.0
    # The hole-edge channel is 1 exactly where a 3 x 3 window holds both a hole and a visible pixel.
    v = vis[0, 0]
    i, j = 5, 7
    win = v[i - 1 : i + 2, j - 1 : j + 2]
    assert float(x[0, 5, i, j]) == float(win.max() - win.min())
    with pytest.raises(ValueError, match="need shown"):
        net.refine(shown[:, :, :8], vis, depth)
    with pytest.raises(ValueError, match="NaN or infinite"):
        net.refine(torch.full_like(shown, math.nan), vis, depth)
    with pytest.raises(ValueError, match="need inputs"):
        net(torch.rand(1, 5, 16, 16))
    with pytest.raises(ValueError, match="must be positive"):
        FrameRefinerConfig(channels=0)


@pytest.mark.parametrize("mode", ["residual_smooth", "residual", "sharpen", "hybrid"])
def test_every_head_starts_as_the_identity_and_stays_in_range_whatever_the_weights(mode):
    net = FrameRefiner(FrameRefinerConfig(image_size=16, channels=8, blocks=1, mode=mode))
    args = _inputs()
    torch.testing.assert_close(net.refine(*args), args[0])
    torch.nn.init.normal_(net.out.weight, std=5.0)
    out = net.refine(*args)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0 and bool(torch.isfinite(out).all())
    assert float((out - args[0]).abs().max()) > 0.01


def test_the_shipped_head_prints_no_checkerboard():
    """A residual whose unfolded 2 x 2 cells alternate (the "residual" head's artifact) is removed by the
    binomial of "residual_smooth": its response at the checkerboard's frequency is 0."""
    net = FrameRefiner(FrameRefinerConfig(image_size=16, channels=8, blocks=1))
    assert net.config.mode == "residual_smooth"
    with torch.no_grad():
        net.out.weight.zero_()
        pattern = torch.tensor([1.0, -1.0, -1.0, 1.0]) * 0.1  # sub-pixels (0,0), (0,1), (1,0), (1,1): a checkerboard
        net.out.bias.copy_(pattern.repeat_interleave(1).repeat(3))  # 3 colours x 4 sub-pixels
    flat = torch.full((1, 3, 16, 16), 0.5)
    _, vis, depth = _inputs(p=1)
    out = net.refine(flat, vis, depth)
    torch.testing.assert_close(out[..., 1:-1, 1:-1], flat[..., 1:-1, 1:-1], atol=1e-6, rtol=0)


def test_folder_round_trips_and_bad_folders_name_the_file(tmp_path):
    net = FrameRefiner(FrameRefinerConfig(image_size=16, channels=8, blocks=1))
    torch.nn.init.normal_(net.out.weight, std=0.01)
    folder = net.save_pretrained(tmp_path / "frame_refiner", metrics={"val": {"psnr": [20.0]}})
    back = FrameRefiner.from_pretrained(folder)
    args = _inputs()
    torch.testing.assert_close(back.refine(*args), net.refine(*args))
    with pytest.raises(FrameRefinerError, match="does not exist"):
        FrameRefiner.from_pretrained(tmp_path / "nowhere")
    (folder / "config.json").write_text('{"type": "navwm-depth-refiner", "version": 1}')
    with pytest.raises(FrameRefinerError, match="not a frame-refiner config"):
        FrameRefiner.from_pretrained(folder)


def test_learning_restores_edges_where_the_inputs_say_they_are():
    """Shown frames are blurred renderings of a bar on a wall; the depth marks the bar. A few hundred
    steps sharpen the bar's edges toward the real ones (loss and the edge error halve) and leave the
    flat wall flat: the gradient energy added lands on the real edges, not off them."""
    from navwm.train.frame_refiner import evaluate_frames

    g = torch.Generator().manual_seed(0)
    s = 16

    def sample(n):
        real = torch.full((n, 3, s, s), 0.8)
        depth = torch.full((n, 1, s, s), 5.0)
        for i, c in enumerate(torch.randint(3, s - 4, (n,), generator=g).tolist()):
            real[i, :, :, c : c + 2] = 0.1
            depth[i, :, :, c : c + 2] = 1.0
        shown = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(real, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
        return shown, torch.ones(n, 1, s, s), depth, real

    torch.manual_seed(0)
    net = FrameRefiner(FrameRefinerConfig(image_size=s, channels=16, blocks=2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    vs, vv, vd, vr = sample(32)
    loss0, _ = frame_refiner_loss(vs, vr)
    for _ in range(300):
        sh, v, d, r = sample(16)
        loss, _ = frame_refiner_loss((sh + net(refiner_inputs(sh, v, d))).clamp(0, 1), r)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    out = net.refine(vs, vv, vd)
    loss1, _ = frame_refiner_loss(out, vr)
    assert float(loss1) < 0.6 * float(loss0), (float(loss1), float(loss0))
    u8 = lambda t: (t * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).numpy()[:, None]  # noqa: E731  (S, 1, H, W, 3)
    ev = evaluate_frames(u8(out), u8(vr), u8(vs))
    before = evaluate_frames(u8(vs), u8(vr))
    assert ev["sharpness"][0] > before["sharpness"][0] + 0.2 and ev["psnr"][0] > before["psnr"][0]
    assert ev["added_on_edges"] > 0.1 and abs(ev["added_off_edges"]) < 0.5 * ev["added_on_edges"], ev


def test_added_energy_split_tells_an_unsharp_mask_from_the_truth():
    """Turning a blurred bar into the real one adds energy on the real edges and takes the blur's spread
    away off them; texture the future does not have adds energy off them."""
    from navwm.train.frame_refiner import evaluate_frames

    rng = np.random.default_rng(0)
    real = np.full((4, 1, 16, 16, 3), 200, np.uint8)
    real[..., :, 6:9, :] = 30  # a bar: the real edges
    base = real.copy()
    base[..., :, 5:10, :] = 115  # the bar blurred
    noisy = np.clip(base.astype(int) + rng.integers(-25, 26, base.shape), 0, 255).astype(np.uint8)  # texture that is not there
    on_truth = evaluate_frames(real, real, base)
    on_noise = evaluate_frames(noisy, real, base)
    assert on_truth["added_on_edges"] > 0 and on_truth["added_off_edges"] < 0
    assert on_noise["added_off_edges"] > 0.05 and evaluate_frames(base, real, base)["added_on_edges"] == 0.0


def test_predictor_refines_only_the_shown_frames(tmp_path):
    pr = _tiny_predictor()
    s = pr.cfg.frames.image_size
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 256, (pr.cfg.frames.context, s, s, 3), dtype=np.uint8)
    obs = rng.integers(0, 256, (s, s, 3), dtype=np.uint8)
    enc = pr.encode(ctx, obs)
    wp = torch.tensor([[[[0.5, 0.0, 0.0], [1.0, 0.1, 0.1]]]])
    lat, prior = pr.imagine_latents(enc, wp, 0.25, generator=torch.Generator().manual_seed(0))
    shown0, gen0, warp0 = pr.render_imagined(lat[0, 0], prior)
    with pytest.raises(ValueError, match="frame refiner is for"):
        pr.attach_frame_refiner(FrameRefiner(FrameRefinerConfig(image_size=2 * s)))
    net = FrameRefiner(FrameRefinerConfig(image_size=s, channels=8, blocks=1, mode="residual"))
    torch.nn.init.constant_(net.out.bias, 0.2)  # a visible change: +0.2 everywhere
    net.save_pretrained(tmp_path / "ck" / "frame_refiner")
    pr.attach_planning(tmp_path / "ck")
    assert pr.frame_refiner is not None
    shown1, gen1, warp1 = pr.render_imagined(lat[0, 0], prior)
    assert np.array_equal(gen0, gen1) and np.array_equal(warp0, warp1)
    d = shown1.astype(int) - shown0.astype(int)
    assert (d >= 0).all() and d.mean() > 30  # brighter by ~51 / 255 where not clipped
    pr.attach_frame_refiner(None)
    assert np.array_equal(pr.render_imagined(lat[0, 0], prior)[0], shown0)
    FrameRefiner(FrameRefinerConfig(image_size=2 * s)).save_pretrained(tmp_path / "other" / "frame_refiner")
    with pytest.raises(ValueError, match=r"other.frame_refiner: the frame refiner is for"):
        pr.attach_planning(tmp_path / "other")


def test_trainer_refuses_bad_folders_in_one_line(tmp_path, capsys):
    from navwm.train.frame_refiner import main

    with pytest.raises(SystemExit) as e:
        main(["--ckpt", str(tmp_path / "nowhere"), "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "nowhere" in err and len(err.strip().splitlines()) == 1
    assert err.startswith("navwm-train-frame-refiner: error:")
    for flag, value, says in (("--energy-window", "4", "energy_window must be an odd"), ("--steps", "0", "steps must be >= 1"),
                              ("--energy-weight", "-1", "loss weights >= 0")):
        with pytest.raises(SystemExit) as e:
            main(["--ckpt", str(tmp_path / "nowhere"), "--data", str(tmp_path), "--out", str(tmp_path / "run"), flag, value])
        err = capsys.readouterr().err
        assert e.value.code == 2 and says in err and len(err.strip().splitlines()) == 1, err


def test_sharpen_mode_cannot_draw_detail_the_frame_does_not_have():
    """Whatever its weights, the "sharpen" head only scales the shown frame's own detail bands: a flat
    frame stays flat, and a frame with one edge changes only near it (the bands' reach, 3 sigma)."""
    from navwm.model.frame_refiner import BAND_SIGMAS, detail_bands, gaussian_blur

    net = FrameRefiner(FrameRefinerConfig(image_size=16, channels=8, blocks=1, mode="sharpen"))
    torch.nn.init.normal_(net.out.weight, std=3.0)
    torch.nn.init.normal_(net.out.bias, std=3.0)
    _, vis, depth = _inputs(p=2)
    flat = torch.full((2, 3, 16, 16), 0.4)
    torch.testing.assert_close(net.refine(flat, vis, depth), flat)
    edge = flat.clone()
    edge[..., 8:] = 0.7
    out = net.refine(edge, vis, depth)
    reach = math.ceil(3 * BAND_SIGMAS[-1])  # the widest blur's radius: pixels farther from the edge see flat
    torch.testing.assert_close(out[..., : 8 - reach], edge[..., : 8 - reach])
    assert float((out - edge).abs().max()) > 0.01  # it did change the edge
    torch.testing.assert_close(detail_bands(edge).sum(1), edge - gaussian_blur(edge, BAND_SIGMAS[-1]))
    with pytest.raises(ValueError, match="mode must be"):
        FrameRefinerConfig(mode="gan")


def test_trainer_end_to_end_on_a_tiny_root(tmp_path):
    """build_cache on a tiny GNM root (train outside the carve, the carve, a test group) with a tiny
    NavWM: the shown frames it caches are what the predictor shows; a short training run writes a
    refiner whose validation figures are the evaluator's on its own refined frames."""
    from navwm.data.gnm import write_data_config, write_splits, write_trajectory
    from navwm.train.frame_refiner import FrameRefinerTrainConfig, build_cache, evaluate_frames, refine_frames, train_frame_refiner

    pr = _tiny_predictor()
    s = pr.cfg.frames.image_size
    rng = np.random.default_rng(0)
    names = [f"t{i}" for i in range(5)]
    for i, name in enumerate(names + ["x0"]):
        t = 16
        yaw = np.cumsum(rng.uniform(-0.2, 0.2, t))
        pos = np.cumsum(np.stack([0.25 * np.cos(yaw), 0.25 * np.sin(yaw)], 1), axis=0)
        rgb = rng.integers(0, 256, (t, s, s, 3)).astype(np.uint8)
        depth = rng.uniform(0.5, 8.0, (t, s, s)).astype(np.float32)
        write_trajectory(tmp_path, "navwm_a", name, rgb, pos, yaw, depth=depth, meta={"scene": {"family": "office", "seed": i}})
    write_splits(tmp_path, "navwm_a", names, ["x0"])
    write_data_config(tmp_path, {"navwm_a": {"metric_waypoint_spacing": 0.25}})
    train = build_cache(pr, str(tmp_path), "train", 6)
    val = build_cache(pr, str(tmp_path), "val", 4)
    test = build_cache(pr, str(tmp_path), "seen", 2)
    n = pr.cfg.frames.horizon
    assert train["shown"].shape[1:] == (n, 3, s, s) and train["visible"].shape[1:] == (n, 1, s, s) and train["real"].dtype == np.uint8
    assert len(test["shown"]) == 2 and val["depth"].dtype == np.float16
    with pytest.raises(ValueError, match="split must be"):
        build_cache(pr, str(tmp_path), "test", 2)
    cfg = FrameRefinerTrainConfig(samples=6, val_samples=4, steps=6, batch=4, val_every=3)
    net, metrics = train_frame_refiner(train, val, cfg, FrameRefinerConfig(image_size=s, channels=8, blocks=1), log=lambda *_: None,
                                       metrics_file=tmp_path / "metrics.csv")  # fmt: skip
    real = val["real"].transpose(0, 1, 3, 4, 2)
    again = evaluate_frames(refine_frames(net, val), real, refine_frames(None, val))
    assert metrics["val"]["psnr"] == pytest.approx(again["psnr"]) and len(metrics["val_shown"]["sharpness"]) == n
    assert (tmp_path / "metrics.csv").read_text().count("\n") == cfg.steps + 1
    pr.attach_frame_refiner(net)
    with pytest.raises(ValueError, match="detached"):
        build_cache(pr, str(tmp_path), "val", 4)


def test_the_explorer_keeps_the_frames_before_the_refiner(tmp_path):
    """Predictor.predict and the explorer's decisions carry the shown frames before the frame refiner
    beside the refined ones (the Plan tab's "before the frame refiner" row), and only when one is attached."""
    from app.state import PlanView
    from navwm.explore import Settings, decide

    pr = _tiny_predictor()
    s, m = pr.cfg.frames.image_size, pr.cfg.frames.context
    frames = np.random.default_rng(3).integers(0, 255, (m + 2, s, s, 3), dtype=np.uint8)
    d0 = decide(pr, frames[:m], frames[m], frames[m + 1], Settings(steps=1))
    assert d0.unrefined_frames is None and pr.predict(frames[:m], frames[m], frames[m + 1]).unrefined is None
    net = FrameRefiner(FrameRefinerConfig(image_size=s, channels=8, blocks=1, mode="residual"))
    torch.nn.init.constant_(net.out.bias, 0.2)
    pr.attach_frame_refiner(net)
    d = decide(pr, frames[:m], frames[m], frames[m + 1], Settings(steps=1))
    assert d.ready.all() and d.unrefined_frames.shape == d.frames.shape
    np.testing.assert_array_equal(d.unrefined_frames, d0.frames)  # the same latents and prior: the frames of before
    assert (d.frames.astype(int) - d.unrefined_frames.astype(int)).mean() > 30
    pred = pr.predict(frames[:m], frames[m], frames[m + 1])
    assert pred.unrefined.shape == pred.frames.shape and not np.array_equal(pred.unrefined, pred.frames)

    class Obs:  # what PlanView.of reads of an observation
        spacing, pose = 0.25, np.zeros(3)

    view = PlanView.of(d, Obs(), None)
    assert view.unrefined_frames is d.unrefined_frames
