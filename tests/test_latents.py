"""Latent cache and LatentNavDataset on a tiny generated benchmark, trained end to end (tiny preset)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from navwm.data import generate as gen
from navwm.data.dataset import NavSampleDataset
from navwm.data.spec import parse_spec
from navwm.model.config import preset
from navwm.train.cli import train_main
from navwm.train.latents import CacheError, LatentNavDataset, build_latent_cache
from navwm.train.vae import load_vae, main as vae_main

SPEC = {
    "version": 1, "global_seed": 3, "image": {"width": 32, "height": 32, "hfov_deg": 90.0}, "driver": {"max_steps": 40},
    "families": {"office": {"role": "seen", "train_seeds": [0], "test_seeds": [100], "routes_per_scene": 1}},
}


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    base = tmp_path_factory.mktemp("lat")
    data = base / "data"
    gen.generate(parse_spec(SPEC, "test-spec"), data, workers=1, progress=False)
    assert vae_main(["--data", str(data), "--out", str(base / "vae"), "--preset", "tiny", "--steps", "3", "--batch", "8"]) == 0
    cfg = preset("tiny")
    cache = build_latent_cache(data, base / "vae" / "final", base / "cache", cfg.reasoning_size, cfg.frames.image_size)
    return base, data, cache


def test_cache_contents_and_resume(pipeline):
    base, data, cache = pipeline
    vae = load_vae(base / "vae" / "final")
    man = json.loads((cache / "manifest.json").read_text())
    assert man["scaling_factor"] == pytest.approx(vae.config.scaling_factor) and vae.config.scaling_factor != 1.0
    files = sorted(cache.rglob("*.npz"))
    assert files and not list(cache.rglob(".*tmp*"))
    with np.load(files[0]) as z:
        assert z["latents"].dtype == np.float16 and z["latents"].shape[1:] == (4, 8, 8)
        r = preset("tiny").reasoning_size
        assert z["depth"].shape[1:] == (r, r) and z["semantic"].dtype == np.uint8
    before = {f: f.stat().st_mtime_ns for f in files}
    cfg = preset("tiny")
    build_latent_cache(data, base / "vae" / "final", cache, cfg.reasoning_size, cfg.frames.image_size)  # skips finished
    assert {f: f.stat().st_mtime_ns for f in files} == before
    with pytest.raises(CacheError, match="other settings"):
        build_latent_cache(data, base / "vae" / "final", cache, 99, cfg.frames.image_size)


def test_latent_dataset_matches_image_dataset_plan(pipeline):
    base, data, cache = pipeline
    vae = load_vae(base / "vae" / "final")
    cfg = preset("tiny", vae=vae.config)
    ds = LatentNavDataset(data, cache, "train", cfg, seed=5)
    img = NavSampleDataset(data, "train", context=cfg.frames.context, horizon=cfg.frames.horizon, seed=5)
    assert len(ds) == len(img) > 0
    # The training goals come from the model config's range (which the image dataset's default equals).
    assert ds.samples.cfg.goal_offset == cfg.frames.goal_offset == img.cfg.goal_offset
    near = LatentNavDataset(data, cache, "train", preset("tiny", vae=vae.config, frames=dataclasses.replace(cfg.frames, goal_offset_max=3)), seed=5)
    assert all(near.samples.plan(i, 0)[2] - near.samples.plan(i, 0)[1] <= 3 for i in range(len(near)))
    b1, b2 = ds.batch(np.arange(4), epoch=2), ds.batch(np.arange(4), epoch=2)
    for k in b1:
        assert torch.equal(b1[k], b2[k]), k
    item = img[3]
    lat = ds.item(3, 0)
    np.testing.assert_allclose(lat["waypoints"], item["waypoints"].numpy(), atol=1e-6)
    assert bool(lat["goal_mask"]) == bool(item["goal_mask"])
    # The goal head's targets: the image dataset's goal pose and the plan's offset (zeros when masked).
    for i in range(len(ds)):
        lat_i, item_i = ds.item(i, 0), img[i]
        if not bool(lat_i["goal_mask"]):
            np.testing.assert_allclose(lat_i["goal_pose"], item_i["goal_pose"].numpy(), atol=1e-5)
            assert int(lat_i["goal_steps"]) == int(item_i["goal_t"] - item_i["t"]) > 0
            break
    else:
        raise AssertionError("no sample with a shown goal")
    # The cached current latent is the VAE encoding of the dataset's current frame.
    with torch.no_grad():
        z = vae.encode_scaled(item["obs"][None])[0].numpy()
    np.testing.assert_allclose(lat["obs"], z, atol=2e-2)
    with pytest.raises(CacheError, match="scaled by"):
        LatentNavDataset(data, cache, "train", preset("tiny"))


def test_train_on_cached_benchmark(pipeline, tmp_path):
    base, data, cache = pipeline
    assert train_main(["--preset", "tiny", "--out", str(tmp_path / "run"), "--data", str(data), "--cache", str(cache),
                       "--vae", str(base / "vae" / "final"), "--steps", "3", "--batch", "4"]) == 0
    assert (tmp_path / "run" / "stage1" / "final" / "model.safetensors").is_file()


def test_expert_targets_train_the_heads_on_the_experts_poses(pipeline, tmp_path):
    """TrajectoryConfig.targets = "expert" (issue 14): samples carry the expert's next poses from
    frame t (the data's expert.npz) as the heads' targets, the world model keeps the recorded ones,
    the anchors come from the expert's ends; a benchmark folder without expert.npz is refused."""
    import shutil

    from navwm.data.gnm import EXPERT_FILE, read_expert_poses
    from navwm.geometry import expert_waypoints

    base, data, cache = pipeline
    vae = load_vae(base / "vae" / "final")
    cfg = preset("tiny", vae=vae.config)
    cfg_e = preset("tiny", vae=vae.config, trajectory=dataclasses.replace(cfg.trajectory, targets="expert"))
    ds, de = LatentNavDataset(data, cache, "train", cfg, seed=5), LatentNavDataset(data, cache, "train", cfg_e, seed=5)
    assert "target_waypoints" not in ds.item(3, 0)
    a, e = ds.item(3, 0), de.item(3, 0)
    np.testing.assert_array_equal(a["waypoints"], e["waypoints"])  # the world model's poses: recorded
    k, t = de.samples.location(3)
    tr = de.samples.trajectories[k]
    want = expert_waypoints(read_expert_poses(tr.directory, len(tr)), tr.position, tr.yaw, t, cfg.frames.horizon, de.samples.spacings[0])
    np.testing.assert_allclose(e["target_waypoints"], want, atol=1e-6)
    assert not np.allclose(e["target_waypoints"], e["waypoints"], atol=1e-3)  # the noisy driver's future is another
    np.testing.assert_allclose(de.anchor_targets()[3], want[-1, :2], atol=1e-6)
    assert train_main(["--preset", "tiny", "--out", str(tmp_path / "run"), "--data", str(data), "--cache", str(cache),
                       "--vae", str(base / "vae" / "final"), "--steps", "2", "--batch", "4", "--targets", "expert"]) == 0
    assert json.loads((tmp_path / "run" / "stage1" / "final" / "config.json").read_text())["trajectory"]["targets"] == "expert"
    bare = tmp_path / "bare"
    shutil.copytree(data, bare)
    victim = next(bare.glob(f"navwm_office/*/{EXPERT_FILE}"))
    victim.unlink()
    with pytest.raises(CacheError, match=f"{victim.parent.name}.*navwm-generate"):
        LatentNavDataset(bare, cache, "train", cfg_e, seed=5)
    with pytest.raises(ValueError, match="targets"):
        dataclasses.replace(cfg.trajectory, targets="planned")
