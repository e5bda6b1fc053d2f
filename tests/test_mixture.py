"""Mixed-dataset training (navwm.train.mixture): a tiny benchmark root and upstream-style GNM
folders without labels (or with navwm-label's pseudo-labels), weighted deterministic sampling,
the tiny preset trained a few steps through `navwm-train --mixture`, and world-reasoning losses
masked, never faked, where a sample has no labels."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from navwm.data import generate as gen
from navwm.data.spec import parse_spec
from navwm.model.config import ReasoningConfig, preset
from navwm.model.losses import semantic_loss
from navwm.model.navwm import NavWM
from navwm.model.vae import KLAutoencoder
from navwm.train.cli import train_main
from navwm.train.latents import CacheError, LatentNavDataset, build_latent_cache
from navwm.train.mixture import MixtureError, MixtureSource, allocate, load_mixture, parse_mixture
from navwm.train.trainer import global_batch_indices
from navwm.train.vae import save_vae

ROOT = Path(__file__).resolve().parents[1]
SPEC = {
    "version": 1, "global_seed": 3, "image": {"width": 32, "height": 32, "hfov_deg": 90.0}, "driver": {"max_steps": 40},
    "families": {"office": {"role": "seen", "train_seeds": [0], "test_seeds": [100], "routes_per_scene": 1}},
}
FEAT_C = 3


def _cache(root, vae, out):
    cfg = preset("tiny")
    return build_latent_cache(root, vae, out, cfg.reasoning_size, cfg.frames.image_size)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """bench: tiny benchmark (exact depth + classes); upstream: GNM folders with frames and poses
    only; one VAE and a latent cache per root; a mixture file over them (relative paths)."""
    from test_labels import write_upstream_root

    base = tmp_path_factory.mktemp("mix")
    gen.generate(parse_spec(SPEC, "test-spec"), base / "bench", workers=1, progress=False)
    write_upstream_root(base / "upstream", {"recon": 0.25, "scand": 0.38}, trajs=2, t=12, hw=(24, 32))
    torch.manual_seed(0)
    vae = save_vae(KLAutoencoder(preset("tiny").vae), base / "vae")
    for r in ("bench", "upstream"):
        _cache(base / r, vae, base / f"cache-{r}")
    mix = {"version": 1, "samples_per_epoch": 40, "members": {
        "bench": {"root": "bench", "cache": "cache-bench", "weight": 3.0, "role": "seen"},
        "upstream": {"root": "upstream", "cache": "cache-upstream", "datasets": ["recon", "scand"], "weight": 1.0},
    }}  # fmt: skip
    (base / "mix.yaml").write_text(yaml.safe_dump(mix, sort_keys=False))
    return base


def _model_cfg(world, **reasoning):
    from navwm.train.vae import load_vae

    over = {"vae": load_vae(world / "vae").config}
    if reasoning:
        over["reasoning"] = ReasoningConfig(channels=16, num_upsamples=2, **reasoning)
    return preset("tiny", **over)


def _indices_of(src: MixtureSource, member: int, epoch: int = 0) -> np.ndarray:
    return np.array([i for i in range(len(src)) if src.locate(i, epoch)[0] == member])


# ----------------------------------------------------------------------------------- config


def test_mixture_file_validation(tmp_path):
    ok = {"members": {"a": {"root": "r", "cache": "c"}}}
    cfg = parse_mixture(ok, "x.yaml", base=tmp_path)
    assert cfg.members[0].root == tmp_path / "r" and cfg.members[0].split == "train" and cfg.seen == cfg.members
    bad = [
        ({"members": {"a": {"root": "r", "cache": "c", "wieght": 2}}}, "unknown key"),
        ({"members": {"a": {"root": "r", "cache": "c", "role": "test"}}}, "role must be one of"),
        ({"members": {"a": {"root": "r", "cache": "c", "weight": 0}}}, "weight must be a positive"),
        ({"members": {"a": {"root": "r"}}}, "cache must be a path"),
        ({"members": {"a": {"root": "r", "cache": "c", "role": "unseen"}}}, "no member has role 'seen'"),
        ({"members": {"a": {"root": "r", "cache": "c", "datasets": ["x", "y"]},
                      "b": {"root": "r", "cache": "c", "datasets": ["y"], "role": "unseen"}}}, r"shares dataset\(s\) \['y'\]"),
        ({"members": {}}, "non-empty mapping"),
        ({"version": 2, "members": ok["members"]}, "version 2"),
        ({"samples_per_epoch": 0, "members": ok["members"]}, "samples_per_epoch"),
    ]  # fmt: skip
    for obj, msg in bad:
        with pytest.raises(MixtureError, match=msg):
            parse_mixture(obj, "x.yaml", base=tmp_path)
    with pytest.raises(MixtureError, match="cannot read"):
        load_mixture(tmp_path / "missing.yaml")
    np.testing.assert_array_equal(allocate(40, np.array([3.0, 1.0])), [30, 10])
    np.testing.assert_array_equal(allocate(10, np.array([1.0, 1.0, 1.0])), [4, 3, 3])
    assert allocate(3, np.array([100.0, 1.0, 1.0])).tolist() == [1, 1, 1]  # every member sampled


def test_shipped_mixture_configs():
    ex = load_mixture(ROOT / "scenes" / "mixture_gnm_example.yaml")
    assert [m.name for m in ex.seen] == ["recon", "scand", "go_stanford", "sacson"]
    assert [m.name for m in ex.unseen] == ["tartan_drive"] and ex.unseen[0].split == "test"
    bench = load_mixture(ROOT / "scenes" / "mixture_benchmark.yaml")
    spec = json.loads((ROOT / "scenes" / "benchmark.json").read_text())
    roles = {f"navwm_{f}": v["role"] for f, v in spec["families"].items()}
    got = {d: m.role for m in bench.members for d in m.datasets}
    assert got == roles  # every family once, forest held out as unseen like TartanDrive
    assert {m.root.resolve() for m in bench.members} == {(ROOT / "data" / "benchmark").resolve()}
    assert {m.cache.resolve() for m in bench.members} == {(ROOT / "cache" / "latents").resolve()}


# ----------------------------------------------------------------------------------- sampling


def test_weighted_deterministic_sampling(world):
    cfg = _model_cfg(world)
    src = MixtureSource(load_mixture(world / "mix.yaml"), cfg, seed=7)
    assert len(src) == 40 and src.counts.tolist() == [30, 10]
    bench_n, up_n = src.sizes.tolist()
    # per epoch, each member's virtual samples are a permutation (cycled when upweighted)
    for epoch in (0, 1):
        locs = [src.locate(i, epoch) for i in range(len(src))]
        for k, n in ((0, bench_n), (1, up_n)):
            js = [j for kk, j, _ in locs if kk == k]
            assert len(js) == src.counts[k]
            if src.counts[k] <= n:
                assert len(set(js)) == len(js)
            else:  # every sample of the member, each cycle with its own member epoch
                assert set(js) == set(range(n)) and len({e for kk, _, e in locs if kk == k}) == src.cycles[k]
    assert [src.locate(i, 0) for i in range(40)] != [src.locate(i, 1) for i in range(40)]
    # a pure function of (seed, epoch, index): a second source, or two DDP ranks, give the same samples
    other = MixtureSource(load_mixture(world / "mix.yaml"), cfg, seed=7)
    idx, epoch = global_batch_indices(len(src), 13, 8, 7)
    full = src.batch(idx, epoch)
    halves = [other.batch(idx[r * 4 : (r + 1) * 4], epoch) for r in range(2)]
    for key in full:
        torch.testing.assert_close(full[key], torch.cat([h[key] for h in halves]), rtol=0, atol=0)
    # each member keeps its datasets' metric_waypoint_spacing; upstream samples have no labels
    up = src.batch(_indices_of(src, 1), 0)
    assert sorted(set(up["spacing"].tolist())) == pytest.approx([0.25, 0.38]) and not up["has_depth"].any() and not up["has_semantic"].any()
    bench = src.batch(_indices_of(src, 0), 0)
    assert bench["has_depth"].all() and bench["has_semantic"].all()
    assert src.anchor_targets().shape == (40, 2)


def test_members_must_share_the_vae(world, tmp_path):
    torch.manual_seed(1)
    other = save_vae(KLAutoencoder(preset("tiny").vae), tmp_path / "vae2")
    _cache(world / "upstream", other, tmp_path / "cache2")
    mix = {"members": {"bench": {"root": str(world / "bench"), "cache": str(world / "cache-bench")},
                       "up": {"root": str(world / "upstream"), "cache": str(tmp_path / "cache2")}}}  # fmt: skip
    with pytest.raises(MixtureError, match="different VAE"):
        MixtureSource(parse_mixture(mix), _model_cfg(world))


# ----------------------------------------------------------------------------------- training + masking


def _reasoning_grads(model: NavWM, batch) -> tuple[dict, float]:
    model.zero_grad(set_to_none=True)
    loss, logs = model.loss(batch, stage=1)
    loss.backward()
    g = [p.grad for p in model.reasoning.parameters()]
    return logs, sum(float(x.abs().sum()) for x in g if x is not None)


def test_train_tiny_on_a_mixture_with_masked_reasoning(world, tmp_path):
    out = tmp_path / "run"
    assert train_main(["--preset", "tiny", "--mixture", str(world / "mix.yaml"), "--vae", str(world / "vae"), "--out", str(out),
                       "--steps", "3", "--batch", "4", "--threads", "1", "--log-every", "1"]) == 0  # fmt: skip
    assert (out / "stage1" / "final" / "model.safetensors").is_file()
    with pytest.raises(SystemExit, match="drop --data"):
        train_main(["--preset", "tiny", "--mixture", str(world / "mix.yaml"), "--data", str(world / "bench"), "--out", str(tmp_path / "x"), "--steps", "1"])

    cfg = _model_cfg(world)
    src = MixtureSource(load_mixture(world / "mix.yaml"), cfg, seed=0)
    torch.manual_seed(0)
    model = NavWM(cfg).train()
    up, bench = _indices_of(src, 1)[:4], _indices_of(src, 0)[:4]
    # Only unlabelled (upstream) samples: no reasoning loss and a zero gradient into the head.
    logs, g = _reasoning_grads(model, src.batch(up, 0))
    assert "reason" not in logs and "depth_si" not in logs and "semantic" not in logs and g == 0.0
    logs, g = _reasoning_grads(model, src.batch(bench, 0))
    assert logs["reason"] > 0 and g > 0
    # A mixed batch: the reasoning losses are those of its labelled half alone (nothing faked for the rest).
    mixed_logs, _ = _reasoning_grads(model, src.batch(np.concatenate([bench[:2], up[:2]]), 0))
    alone_logs, _ = _reasoning_grads(model, src.batch(bench[:2], 0))
    for k in ("depth_si", "semantic"):
        assert mixed_logs[k] == pytest.approx(alone_logs[k], rel=1e-5, abs=1e-6)


def test_features_mode_on_pseudo_labelled_data(world, tmp_path):
    """A root cached before labelling is re-encoded once navwm-label wrote its labels; a
    features-mode model then trains on its feature maps and on the benchmark's depth only."""
    from test_labels import save_tiny_models, write_upstream_root

    from navwm.data import labels

    real = write_upstream_root(tmp_path / "real", {"sacson": 0.255}, trajs=2, t=12, hw=(24, 32), seed=3)
    cache = _cache(real, world / "vae", tmp_path / "cache-real")
    before = {p: p.stat().st_mtime_ns for p in cache.rglob("*.npz")}
    d, s = save_tiny_models(tmp_path / "models")
    r = preset("tiny").reasoning_size
    assert labels.main(["--data", str(real), "--depth-model", str(d), "--sam-model", str(s), "--preset", "tiny",
                        "--channels", str(FEAT_C), "--threads", "1"]) == 0  # fmt: skip
    _cache(real, world / "vae", cache)
    for p, t in before.items():
        assert p.stat().st_mtime_ns != t  # gained labels: encoded again
        with np.load(p) as z:
            assert z["features"].shape[1:] == (FEAT_C, r, r) and z["features"].dtype == np.float16 and "depth" in z.files
    after = {p: p.stat().st_mtime_ns for p in cache.rglob("*.npz")}
    _cache(real, world / "vae", cache)
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.npz")} == after  # and then skipped

    mix = {"members": {"bench": {"root": str(world / "bench"), "cache": str(world / "cache-bench")},
                       "real": {"root": str(real), "cache": str(cache)}}}  # fmt: skip
    (tmp_path / "mix.json").write_text(json.dumps(mix))
    cfg = _model_cfg(world, semantic_mode="features", semantic_channels=FEAT_C)
    src = MixtureSource(load_mixture(tmp_path / "mix.json"), cfg)
    b = src.batch(_indices_of(src, 0)[:2], 0)  # benchmark: exact depth, no feature maps in features mode
    assert b["has_depth"].all() and not b["has_semantic"].any() and b["future_semantic"].shape == (2, 2, FEAT_C, r, r)
    b = src.batch(_indices_of(src, 1)[:2], 0)  # pseudo-labelled: both
    assert b["has_depth"].all() and b["has_semantic"].all() and b["future_semantic"].dtype == torch.float32
    torch.manual_seed(0)
    model = NavWM(cfg).train()
    _, logs = model.loss(b, stage=1)
    assert logs["semantic"] > 0 and "depth_si" in logs
    assert train_main(["--preset", "tiny", "--mixture", str(tmp_path / "mix.json"), "--vae", str(world / "vae"),
                       "--out", str(tmp_path / "run"), "--steps", "2", "--batch", "4", "--threads", "1",
                       "--semantic-mode", "features", "--semantic-channels", str(FEAT_C)]) == 0  # fmt: skip
    saved = json.loads((tmp_path / "run" / "stage1" / "final" / "config.json").read_text())
    assert saved["reasoning"]["semantic_mode"] == "features" and saved["reasoning"]["semantic_channels"] == FEAT_C
    with pytest.raises(CacheError, match="semantic feature channels"):
        LatentNavDataset(real, cache, "train", _model_cfg(world, semantic_mode="features", semantic_channels=FEAT_C + 1))


def test_feature_loss_masks_and_shapes():
    pred = torch.zeros(2, 2, 3, 4, 4)
    tgt = torch.ones(2, 2, 3, 4, 4)
    tgt[1] = float("nan")  # a missing map counts for nothing
    assert float(semantic_loss(pred, tgt, "features")) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="semantic_channels"):
        semantic_loss(pred, torch.ones(2, 2, 1, 4, 4), "features")


@pytest.mark.slow
def test_torchrun_ranks_with_and_without_labels(world, tmp_path):
    """Two DDP ranks whose local batches differ in labels (one sample each, bench or upstream):
    the reasoning head stays in every rank's graph, so the run neither hangs nor fails."""
    import csv
    import os
    import socket
    import subprocess
    import sys

    mix = {"members": {"bench": {"root": str(world / "bench"), "cache": str(world / "cache-bench")},
                       "up": {"root": str(world / "upstream"), "cache": str(world / "cache-upstream")}}}  # fmt: skip
    (tmp_path / "mix.yaml").write_text(yaml.safe_dump(mix))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
                        "--master_port", str(port), "-m", "navwm.train.cli", "--preset", "tiny", "--mixture", str(tmp_path / "mix.yaml"),
                        "--vae", str(world / "vae"), "--out", str(tmp_path / "run"), "--steps", "8", "--batch", "2", "--threads", "1",
                        "--log-every", "1"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    with (tmp_path / "run" / "stage1" / "metrics_stage1.csv").open() as f:
        reason = [row["reason"] for row in csv.DictReader(f)]  # rank 0's own batch
    assert len(reason) == 8 and "" in reason and any(reason)
