"""navwm-label: Depth Anything + SAM pseudo-labels from tiny random `transformers` models saved to
disk and loaded back through the CLI (nothing is downloaded): shapes and dtypes, resume / skip,
an interrupted run, clear errors, the feature PCA and the depth conversion."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from navwm.data import labels
from navwm.data.gnm import (GNMRoot, load_trajectory_dir, read_depth, read_frame, read_semantic_features,
                            write_data_config, write_splits, write_trajectory)  # fmt: skip

transformers = pytest.importorskip("transformers")  # the `labels` extra (in the `test` extra too)

SIZE, CHANNELS, T = 4, 3, 5  # feature map side r, PCA channels C, frames per trajectory


def save_tiny_models(base: Path, depth_kind: str = "relative", processors: bool = True) -> tuple[Path, Path]:
    """A tiny Depth Anything (Dinov2 backbone) and a tiny SAM, random weights, saved with
    save_pretrained; the depth folder gets a preprocessor config (the processor path), SAM none
    (our own preprocessing) unless `processors` is False for both."""
    from transformers import (DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor,
                              SamConfig, SamMaskDecoderConfig, SamModel, SamPromptEncoderConfig, SamVisionConfig)  # fmt: skip

    torch.manual_seed(0)
    bb = Dinov2Config(hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32, image_size=56,
                      patch_size=14, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)  # fmt: skip
    extra = {"max_depth": 20} if depth_kind == "metric" else {}
    da = DepthAnythingForDepthEstimation(DepthAnythingConfig(
        backbone_config=bb, reassemble_hidden_size=16, neck_hidden_sizes=[8, 8, 16, 16], fusion_hidden_size=8,
        head_hidden_size=4, patch_size=14, depth_estimation_type=depth_kind, **extra)).eval()  # fmt: skip
    with torch.no_grad():  # random init gives a constant map; make the output vary (and hit 0 somewhere)
        for p in da.parameters():
            p.add_(torch.randn_like(p) * 0.3)
        da.head.conv3.bias.fill_(1.0 if depth_kind == "relative" else 0.0)
    dpath = base / f"depth-{depth_kind}"
    da.save_pretrained(dpath)
    if processors:
        DPTImageProcessor(size={"height": 56, "width": 56}, keep_aspect_ratio=True, ensure_multiple_of=14).save_pretrained(dpath)
    vc = SamVisionConfig(hidden_size=16, output_channels=8, num_hidden_layers=2, num_attention_heads=2, image_size=64, patch_size=8,
                         window_size=2, global_attn_indexes=[1], mlp_dim=32, num_pos_feats=4, initializer_range=0.2)  # fmt: skip
    sam = SamModel(SamConfig(vision_config=vc,
                             prompt_encoder_config=SamPromptEncoderConfig(hidden_size=8, image_size=64, patch_size=8, mask_input_channels=4),
                             mask_decoder_config=SamMaskDecoderConfig(hidden_size=8, mlp_dim=16, num_hidden_layers=1, num_attention_heads=2,
                                                                      iou_head_hidden_dim=8))).eval()  # fmt: skip
    spath = base / "sam"
    sam.save_pretrained(spath)
    return dpath, spath


def smooth_frames(rng: np.random.Generator, t: int, h: int, w: int) -> np.ndarray:
    """(t, h, w, 3) uint8 blurred noise, so the models see structure rather than white noise."""
    import cv2

    raw = rng.uniform(0, 255, (t, h // 4 + 1, w // 4 + 1, 3)).astype(np.float32)
    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_CUBIC) for f in raw]).clip(0, 255).astype(np.uint8)


def write_upstream_root(root: Path, datasets: dict[str, float], trajs: int = 2, t: int = T, hw=(24, 32), seed: int = 0) -> Path:
    """An upstream-style GNM root: frames + traj_data.pkl only (no depth / semantic / meta), with
    data_config.yaml spacings and train / test splits (the last trajectory of each dataset is test)."""
    rng = np.random.default_rng(seed)
    for ds in datasets:
        names = []
        for k in range(trajs):
            yaw = np.cumsum(rng.normal(0, 0.1, t))
            pos = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * datasets[ds], 0)
            name = f"{ds}_traj{k}"
            write_trajectory(root, ds, name, smooth_frames(rng, t, *hw), pos, yaw)
            names.append(name)
        write_splits(root, ds, names[:-1] or names, names[-1:] if len(names) > 1 else [])
    write_data_config(root, {ds: {"metric_waypoint_spacing": s} for ds, s in datasets.items()})
    return root


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return save_tiny_models(tmp_path_factory.mktemp("models"))


@pytest.fixture()
def root(tmp_path):
    """Two datasets: `recon` (upstream, no labels) and `scand`, one of whose trajectories carries
    its own (sensor) depth that the labeller must keep."""
    r = write_upstream_root(tmp_path / "gnm", {"recon": 0.25, "scand": 0.38})
    sensor = np.full((T, 24, 32), 3.0, np.float32)
    tr = load_trajectory_dir(r / "scand" / "scand_traj0")
    rgb = np.stack([read_frame(p) for p in tr.frames])
    write_trajectory(r, "scand", "scand_traj0", rgb, tr.position, tr.yaw, depth=sensor)
    return r


def _run(root, models, *extra):
    d, s = models
    return labels.main(["--data", str(root), "--depth-model", str(d), "--sam-model", str(s), "--size", str(SIZE),
                        "--channels", str(CHANNELS), "--batch", "2", "--threads", "1", *extra])  # fmt: skip


def _label_files(root: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file() and ("depth" in p.parts or labels.SEMANTIC_FEATURES_DIR in p.parts
                                                                                or p.name in (labels.MARKER_FILE, labels.PCA_FILE, labels.MANIFEST_FILE))}  # fmt: skip


def _no_temporaries(root: Path) -> None:
    assert not [p for p in root.rglob("*") if p.name.startswith((labels.TMP_PREFIX, "."))], "temporary files left behind"


def test_labels_written_with_the_right_shapes_and_dtypes(root, models):
    assert _run(root, models) == 0
    gnm = GNMRoot(root)
    man = json.loads((root / labels.MANIFEST_FILE).read_text())
    assert man["depth"]["kind"] == "relative" and man["semantic"]["channels"] == CHANNELS and man["semantic"]["size"] == SIZE
    assert man["semantic"]["encoder_channels"] == 8 and 0 < man["semantic"]["reduction"]["explained_variance"] <= 1
    for ds, name in [("recon", "recon_traj0"), ("recon", "recon_traj1"), ("scand", "scand_traj0"), ("scand", "scand_traj1")]:
        tr = gnm.load_trajectory(ds, name)
        assert tr.depth is not None and tr.semantic_features is not None and len(tr.semantic_features) == T
        for i in range(T):
            raw = np.load(tr.semantic_features[i], allow_pickle=False)
            assert raw.dtype == np.float16 and raw.shape == (CHANNELS, SIZE, SIZE) and np.isfinite(raw).all()
            d = read_depth(tr.depth[i])  # uint16 millimetres PNG, frame-sized
            assert d.shape == (24, 32)
        marker = json.loads((tr.directory / labels.MARKER_FILE).read_text())
        assert marker["complete"] and marker["frames"] == T
        if name == "scand_traj0":  # sensor depth kept, byte for byte
            assert marker["depth"] == "kept" and np.all(read_depth(tr.depth[0]) == 3.0)
        else:
            assert marker["depth"] == "pseudo" and marker["depth_kind"] == "relative"
            d = read_depth(tr.depth[0])
            # median 2 m before the pixels past the uint16 range are cut (exact: test_depth_conversions),
            # then the trajectory's odometry scale (the robot moves here, so there is one)
            scale = marker["depth_scale_from_odometry"]
            assert scale is not None and 1 / 16 <= scale <= 16
            assert (d > 0).mean() > 0.3 and 1.0 < np.median(d[d > 0]) / scale < 3.0
    feats = np.stack([read_semantic_features(p) for p in gnm.load_trajectory("recon", "recon_traj0").semantic_features])
    assert feats.std() > 0.1  # the PCA scaling gives O(1) features, not a constant map
    _no_temporaries(root)


def test_second_run_skips_finished_trajectories(root, models, monkeypatch):
    assert _run(root, models) == 0
    before = _label_files(root)

    def boom(*a, **k):
        raise AssertionError("a model was loaded although every trajectory is labelled")

    with monkeypatch.context() as m:
        m.setattr(labels.DepthLabeller, "__init__", boom)
        m.setattr(labels.FeatureEncoder, "__init__", boom)
        assert _run(root, models) == 0
    assert _label_files(root) == before
    # A new trajectory: only it is labelled, with the stored PCA basis.
    write_upstream_root(root, {"recon": 0.25}, trajs=3, seed=1)  # rewrites recon (frames change) and adds recon_traj2
    calls = []
    orig = labels.FeatureEncoder.encode
    monkeypatch.setattr(labels.FeatureEncoder, "encode", lambda self, x: calls.append(len(x)) or orig(self, x))
    assert _run(root, models) == 0
    assert sum(calls) == 3 * T  # the three rewritten recon trajectories (their markers went with them), no refit
    after = _label_files(root)
    assert after[root / labels.PCA_FILE] == before[root / labels.PCA_FILE]
    for p in before:
        if "scand" in p.parts:
            assert after[p] == before[p], p
    assert (root / "recon" / "recon_traj2" / labels.SEMANTIC_FEATURES_DIR / f"{T - 1}.npy").is_file()


def test_interrupted_run_leaves_no_half_written_file(root, models, monkeypatch, capsys):
    calls = {"n": 0}
    orig = labels.FeatureReduction.apply

    def flaky(self, x):  # apply runs once per batch of labelling (not in the PCA fit)
        calls["n"] += 1
        if calls["n"] == 5:  # batch 2 of the second trajectory: mid-trajectory
            raise RuntimeError("simulated crash")
        return orig(self, x)

    with monkeypatch.context() as m:
        m.setattr(labels.FeatureReduction, "apply", flaky)
        with pytest.raises(RuntimeError, match="simulated crash"):
            _run(root, models)
    _no_temporaries(root)
    done = [p.parent for p in root.rglob(labels.MARKER_FILE)]
    assert len(done) == 1  # the first trajectory finished, the second left nothing
    for p in root.rglob("*"):  # every file there is whole
        if p.suffix == ".npy":
            assert read_semantic_features(p).shape == (CHANNELS, SIZE, SIZE)
        elif p.suffix == ".png":
            read_depth(p)
    for tr_dir in (root / "recon").iterdir():
        if tr_dir not in done and tr_dir.is_dir():
            assert not (tr_dir / labels.SEMANTIC_FEATURES_DIR).exists() and not (tr_dir / "depth").exists()
    # A killed run (no exception handler) leaves its temporary folder: the next run removes it.
    stale = root / "recon" / "recon_traj1" / f"{labels.TMP_PREFIX}999-dead" / labels.SEMANTIC_FEATURES_DIR
    stale.mkdir(parents=True)
    (stale / "0.npy").write_bytes(b"half")
    assert _run(root, models) == 0
    _no_temporaries(root)
    assert len(list(root.rglob(labels.MARKER_FILE))) == 4
    assert "labelled 3 trajectories, 1 already done" in capsys.readouterr().out


def test_clear_errors(root, models, tmp_path, capsys):
    d, s = models
    missing = tmp_path / "no-such-model"
    assert labels.main(["--data", str(root), "--depth-model", str(missing), "--sam-model", str(s)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "--depth-model" in err and "nothing is downloaded" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert labels.main(["--data", str(root), "--depth-model", str(d), "--sam-model", str(empty)]) == 2
    assert "no config.json" in capsys.readouterr().err
    assert labels.main(["--data", str(root), "--depth-model", str(s), "--sam-model", str(s), "--size", "4"]) == 2
    assert "expected a 'depth_anything' checkpoint" in capsys.readouterr().err
    assert labels.main(["--data", str(root), "--depth-model", str(d), "--sam-model", str(s), "--depth-kind", "metric"]) == 2
    assert "not --depth-kind metric" in capsys.readouterr().err
    assert labels.main(["--data", str(root), "--depth-model", str(d), "--sam-model", str(s), "--channels", "9"]) == 2
    assert "only 8 channels" in capsys.readouterr().err
    assert _run(root, models) == 0
    capsys.readouterr()
    assert _run(root, models, "--channels", "2") == 2  # other settings than the labels already there
    err = capsys.readouterr().err
    assert "other settings" in err and "channels: 3 -> 2" in err and "--overwrite" in err
    assert _run(root, models, "--channels", "2", "--overwrite") == 0
    assert read_semantic_features(root / "recon" / "recon_traj0" / labels.SEMANTIC_FEATURES_DIR / "0.npy").shape == (2, SIZE, SIZE)


def test_metric_checkpoint_and_both_preprocessing_paths(tmp_path):
    d, s = save_tiny_models(tmp_path, depth_kind="metric", processors=False)
    frames = smooth_frames(np.random.default_rng(0), 3, 24, 32)
    dl = labels.DepthLabeller(d, input_size=28)
    assert dl.kind == "metric" and dl.processor is None
    z = dl.predict(frames)
    assert z.shape == (3, 24, 32) and z.dtype == np.float32 and z.min() >= 0 and 0 < z.max() <= 20.0 + 1e-4  # sigmoid * max_depth
    enc = labels.FeatureEncoder(s, size=SIZE)
    f = enc.encode(frames)
    assert f.shape == (3, 8, SIZE, SIZE) and np.isfinite(f).all()
    # 24 x 32 -> 48 x 64 padded to the 64 x 64 input: the 8 x 8 grid's first 6 rows cover the frame,
    # and only they are pooled.
    x, (rh, rw) = enc._pixels(frames)
    assert (rh, rw) == (48, 64) and x.shape == (3, 3, 64, 64) and float(x[:, :, 48:].abs().max()) == 0.0
    with torch.no_grad():
        emb = enc.model.get_image_embeddings(x)  # (3, 8, 8, 8)
    want = torch.nn.functional.adaptive_avg_pool2d(emb[:, :, :6], SIZE).numpy()
    np.testing.assert_allclose(f, want, rtol=1e-5, atol=1e-6)
    assert not np.allclose(f, torch.nn.functional.adaptive_avg_pool2d(emb, SIZE).numpy(), atol=1e-4)
    # With a preprocessor_config.json the folder's own image processor is used (PIL backend); it
    # resizes with PIL instead of torch, so the features agree closely but not exactly.
    from transformers import SamImageProcessor

    SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64}).save_pretrained(s)
    proc = labels.FeatureEncoder(s, size=SIZE)
    assert proc.processor is not None
    g = proc.encode(frames)
    assert g.shape == f.shape and np.corrcoef(g.ravel(), f.ravel())[0, 1] > 0.9


def test_depth_conversions():
    disp = np.array([[1.0, 2.0], [4.0, 0.0]])
    z = labels.relative_to_depth(disp)
    valid = z > 0
    assert valid.tolist() == [[True, True], [True, False]]
    np.testing.assert_allclose(z[valid] / z[valid][0], [1.0, 0.5, 0.25], rtol=1e-6)  # z ~ 1 / d
    assert np.median(z[valid]) == pytest.approx(labels.RELATIVE_MEDIAN_M)
    far = labels.relative_to_depth(np.array([1.0, 1.0, 1.0, 1e-4]))  # 10000x the median: past uint16 mm
    assert far[-1] == 0.0 and far[0] == pytest.approx(labels.RELATIVE_MEDIAN_M)
    assert labels.relative_to_depth(np.zeros((2, 2))).max() == 0.0
    np.testing.assert_array_equal(labels.metric_to_depth(np.array([-1.0, np.nan, 5.0, 70.0])), [0.0, 0.0, 5.0, 0.0])


def test_pca_recovers_the_principal_directions():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    std = np.array([5.0, 2.0, 0.5, 0.1, 0.1, 0.1])
    x = (rng.normal(size=(20000, 6)) * std) @ basis.T + 3.0  # (P, D)
    red = labels.FeatureReduction.fit(x.sum(0), x.T @ x, len(x), channels=2, fit_frames=1)
    for k in range(2):
        assert abs(red.components[k] @ basis[:, k]) == pytest.approx(1.0, abs=1e-3)
    assert red.explained == pytest.approx((25 + 4) / (std**2).sum(), rel=0.02)
    y = red.apply(x.T.reshape(1, 6, 100, 200))  # (1, C, r, r) from (1, D, r, r)
    assert y.shape == (1, 2, 100, 200)
    assert (y.reshape(2, -1).var(1).mean()) == pytest.approx(1.0, rel=0.02)  # unit average channel variance
    assert abs(y.mean()) < 0.02


def test_import_navwm_never_imports_transformers():
    code = ("import sys, navwm, navwm.data, navwm.data.labels, navwm.data.gnm, navwm.train.latents, navwm.train.cli, "
            "navwm.train.mixture; assert 'transformers' not in sys.modules, 'transformers imported'")  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=Path(__file__).parents[1])
    assert r.returncode == 0, r.stderr


def test_odometry_scale_recovers_the_metric_scale_of_relative_depth():
    """Rendered frames of a robot driving forward, their metric depth divided by 4: the scale is ~4."""
    from navwm.render import CameraIntrinsics, Renderer
    from navwm.scenes import Material, SceneBuilder

    b = SceneBuilder("odometry-scale")
    b.add_quad((-30.0, -30.0), (30.0, 30.0), 0.0, "floor", Material("floor", "checker", (0.6, 0.6, 0.6), (0.3, 0.3, 0.3), 0.5))
    b.add_box_bounds((5.0, -30.0, 0.0), (5.5, 30.0, 3.0), "wall", Material("wall", "brick", (0.7, 0.3, 0.2), (0.8, 0.8, 0.8), 0.25))
    b.add_box_bounds((2.5, -0.5, 0.0), (3.0, 0.3, 1.0), "furniture", Material("box", "noise", (0.2, 0.5, 0.7), (0.1, 0.2, 0.3), 0.2))
    position = np.stack([np.linspace(0.0, 0.8, 5), np.zeros(5)], 1)
    yaw = np.zeros(5)
    out = Renderer(b.build()).render(np.concatenate([position, yaw[:, None]], 1), CameraIntrinsics.from_fov(64, 64, 90.0))
    relative = out.depth / 4.0  # the wrong scale
    s = labels.odometry_depth_scale(out.rgb, relative, position, yaw, hfov_deg=90.0, width=64)
    assert s is not None and abs(np.log(s / 4.0)) < np.log(1.3), s
    assert labels.odometry_depth_scale(out.rgb, relative, np.zeros((5, 2)), yaw) is None  # the robot never moved
