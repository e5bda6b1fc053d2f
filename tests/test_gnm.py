"""GNM format layer: writer -> reader round trip, upstream folders, safe pickle loading, errors."""

from __future__ import annotations

import os
import pickle

import cv2
import numpy as np
import pytest
import torch
import yaml

from navwm.data.gnm import (
    GNMFormatError,
    GNMRoot,
    UnsafePickleError,
    read_traj_data,
    safe_load_pickle,
    write_data_config,
    write_splits,
    write_trajectory,
)


def _smooth_rgb(t: int, h: int = 32, w: int = 32, seed: int = 0) -> np.ndarray:
    # Smooth images so JPEG error stays small and the tolerance below is meaningful.
    yy, xx = np.mgrid[0:h, 0:w]
    frames = [np.stack([128 + 90 * np.sin(xx / 5.0 + i), 128 + 90 * np.cos(yy / 6.0 - i), np.full(xx.shape, 40 + 30 * i)],
                       -1) for i in range(t)]  # fmt: skip
    return np.clip(np.stack(frames), 0, 255).astype(np.uint8)


def _poses(t: int) -> tuple[np.ndarray, np.ndarray]:
    s = np.arange(t, dtype=np.float64)
    return np.stack([0.25 * s, 0.01 * s**2], 1), 0.04 * s


def test_round_trip(tmp_path):
    t = 6
    rgb = _smooth_rgb(t)
    pos, yaw = _poses(t)
    depth = np.random.default_rng(0).uniform(0.2, 30.0, (t, 32, 32)).astype(np.float32)
    depth[:, :3] = 0.0  # sky rows: invalid
    sem = np.random.default_rng(1).integers(0, 14, (t, 32, 32)).astype(np.uint8)
    meta = {"scene": {"family": "office", "seed": 3}, "camera": {"fx": 16.0, "width": 32}, "camera_height": 0.5}
    write_trajectory(tmp_path, "navwm_x", "traj_a", rgb, pos, yaw, depth=depth, semantic=sem, meta=meta)
    write_splits(tmp_path, "navwm_x", ["traj_a"], [])
    write_data_config(tmp_path, {"navwm_x": {"metric_waypoint_spacing": 0.25}})

    root = GNMRoot(tmp_path)
    assert root.datasets == ["navwm_x"]
    assert root.traj_names("navwm_x", "train") == ["traj_a"]
    assert root.traj_names("navwm_x", "test") == []
    assert root.spacing("navwm_x") == 0.25
    tr = root.load_trajectory("navwm_x", "traj_a")
    np.testing.assert_array_equal(tr.position, pos)  # exact: float64 pickled
    np.testing.assert_array_equal(tr.yaw, yaw)
    assert tr.meta == meta
    assert [p.name for p in tr.frames] == [f"{i}.jpg" for i in range(t)]
    for i in range(t):
        back = root.read_frame(tr.frames[i]).astype(np.float32)
        # JPEG q95 on smooth images: mean abs error well under 2 levels, max under 20.
        err = np.abs(back - rgb[i].astype(np.float32))
        assert err.mean() < 2.0 and err.max() < 20.0
        torch.testing.assert_close(torch.from_numpy(root.read_depth(tr.depth[i])), torch.from_numpy(depth[i]),
                                   atol=5e-4 + 1e-7, rtol=0)  # 1 mm quantisation -> <= 0.5 mm error
        np.testing.assert_array_equal(root.read_semantic(tr.semantic[i]), sem[i])
    # Frame 0 as cv2 sees it (BGR on disk): the writer converted RGB -> BGR.
    bgr = cv2.imread(str(tr.frames[0]))
    assert abs(float(bgr[..., 0].mean()) - float(rgb[0, ..., 2].mean())) < 2.0
    # traj_data.pkl is exactly what GNM loaders expect.
    with open(tr.directory / "traj_data.pkl", "rb") as f:
        raw = pickle.load(f)
    assert set(raw) == {"position", "yaw"} and raw["position"].shape == (t, 2) and raw["yaw"].shape == (t,)
    assert raw["position"].dtype == np.float64


def test_depth_clipping_and_invalid(tmp_path):
    rgb = _smooth_rgb(3, 8, 8)
    pos, yaw = _poses(3)
    depth = np.full((3, 8, 8), 2.0, np.float32)
    depth[0, 0, 0] = 100.0  # beyond uint16 millimetres -> clipped to 65.535 m
    depth[0, 0, 1] = np.nan
    depth[0, 0, 2] = -1.0
    write_trajectory(tmp_path, "d", "t", rgb, pos, yaw, depth=depth)
    back = GNMRoot(tmp_path).read_depth(tmp_path / "d" / "t" / "depth" / "0.png")
    assert back[0, 0] == pytest.approx(65.535) and back[0, 1] == 0.0 and back[0, 2] == 0.0
    assert back[1, 1] == pytest.approx(2.0)


def _upstream_folder(root, t: int = 12):
    """A hand-written upstream-style folder: yaw (T, 1), extra files, no depth/semantic/meta."""
    ds = root / "recon"
    pos, yaw = _poses(t)
    for name in ("jackal_2019-08-02_0", "jackal_2019-08-02_1"):
        d = ds / name
        d.mkdir(parents=True)
        for i in range(t):
            cv2.imwrite(str(d / f"{i}.jpg"), _smooth_rgb(1, 24, 40)[0])
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": pos.astype(np.float32), "yaw": yaw[:, None]}, f)
        (d / "notes.txt").write_text("extra file upstream loaders ignore\n")
        (d / "odom.csv").write_text("t,x,y\n")
    splits = root / "splits" / "recon"
    for split, names in (("train", ["jackal_2019-08-02_0"]), ("test", ["jackal_2019-08-02_1"])):
        (splits / split).mkdir(parents=True)
        (splits / split / "traj_names.txt").write_text("\n".join(names) + "\n\n")
    cfg = {"action_stats": {"min": [-2.5, -4], "max": [5, 4]},
           "recon": {"metric_waypoint_spacing": 0.25, "negative_mining": True}}  # fmt: skip
    (root / "my_config.yaml").write_text(yaml.safe_dump(cfg))
    return pos, yaw


def test_upstream_folder_loads(tmp_path):
    pos, yaw = _upstream_folder(tmp_path)
    root = GNMRoot(tmp_path, splits_dir=tmp_path / "splits", data_config=tmp_path / "my_config.yaml")
    assert root.datasets == ["recon"]  # action_stats is not a dataset
    assert root.traj_names("recon", "test") == ["jackal_2019-08-02_1"]
    tr = root.load_trajectory("recon", "jackal_2019-08-02_0")
    assert tr.yaw.shape == (12,) and tr.depth is None and tr.semantic is None and tr.meta is None
    torch.testing.assert_close(torch.from_numpy(tr.yaw), torch.from_numpy(yaw), atol=0, rtol=0)
    assert root.read_frame(tr.frames[3]).shape == (24, 40, 3)


def test_upstream_folder_yields_samples(tmp_path):
    from navwm.data.dataset import NavSampleDataset

    _upstream_folder(tmp_path)
    ds = NavSampleDataset(tmp_path, "train", splits_dir=tmp_path / "splits", data_config=tmp_path / "my_config.yaml",
                          image_size=(16, 16))  # fmt: skip
    assert len(ds) == 12 - 4 - 4
    item = ds[0]
    assert not bool(item["has_depth"]) and not bool(item["has_semantic"])
    assert item["obs"].shape == (3, 16, 16) and item["context"].shape == (4, 3, 16, 16)
    assert torch.all(item["future_depth"] == 0) and torch.all(item["future_semantic"] == 255)
    assert item["spacing"].item() == pytest.approx(0.25)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


class _Plain:
    pass


@pytest.mark.parametrize("payload, refused", [(_Evil(), "system"), ({"position": _Plain()}, "_Plain")])
def test_unsafe_pickle_refused(tmp_path, payload, refused):
    path = tmp_path / "traj_data.pkl"
    path.write_bytes(pickle.dumps(payload))
    with pytest.raises(UnsafePickleError) as e:
        safe_load_pickle(path)
    assert str(path) in str(e.value) and refused in str(e.value)
    with pytest.raises(UnsafePickleError):
        read_traj_data(tmp_path)


def test_safe_pickle_accepts_numpy(tmp_path):
    obj = {"position": np.zeros((3, 2)), "yaw": np.arange(3.0)[:, None], "scalar": np.float32(1.5),
           "list": [1, 2.0, "a"], "i": np.int64(3)}  # fmt: skip
    for proto in (2, 4, 5):
        path = tmp_path / f"p{proto}.pkl"
        path.write_bytes(pickle.dumps(obj, protocol=proto))
        back = safe_load_pickle(path)
        np.testing.assert_array_equal(back["yaw"], obj["yaw"])
        assert back["scalar"] == np.float32(1.5) and back["list"] == [1, 2.0, "a"]
    # Upstream files were written by numpy 1.x, whose pickles name `numpy.core.multiarray`
    # (protocol 2 stores globals as newline-terminated text, so the rename keeps it valid).
    old = pickle.dumps(obj, protocol=2).replace(b"numpy._core", b"numpy.core")
    (tmp_path / "old.pkl").write_bytes(old)
    np.testing.assert_array_equal(safe_load_pickle(tmp_path / "old.pkl")["position"], obj["position"])


def test_truncated_pickle(tmp_path):
    d = tmp_path / "traj"
    d.mkdir()
    blob = pickle.dumps({"position": np.zeros((40, 2)), "yaw": np.zeros(40)}, protocol=4)
    (d / "traj_data.pkl").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(GNMFormatError) as e:
        read_traj_data(d)
    assert str(d / "traj_data.pkl") in str(e.value)
    assert not isinstance(e.value, UnsafePickleError)


@pytest.mark.parametrize(
    "content, msg",
    [({"position": np.zeros((4, 3)), "yaw": np.zeros(4)}, "position"),
     ({"position": np.zeros((4, 2)), "yaw": np.zeros(5)}, "yaw"),
     ({"position": np.full((4, 2), np.nan), "yaw": np.zeros(4)}, "NaN"),
     ({"yaw": np.zeros(4)}, "missing")],
)  # fmt: skip
def test_bad_traj_data(tmp_path, content, msg):
    (tmp_path / "traj_data.pkl").write_bytes(pickle.dumps(content))
    with pytest.raises(GNMFormatError) as e:
        read_traj_data(tmp_path)
    assert "traj_data.pkl" in str(e.value) and msg in str(e.value)


def test_missing_image_names_file(tmp_path):
    rgb = _smooth_rgb(5, 8, 8)
    pos, yaw = _poses(5)
    d = write_trajectory(tmp_path, "ds", "t0", rgb, pos, yaw)
    os.remove(d / "2.jpg")
    root = GNMRoot(tmp_path)
    tr = root.load_trajectory("ds", "t0")  # first / last present
    with pytest.raises(GNMFormatError) as e:
        root.read_frame(tr.frames[2])
    assert str(d / "2.jpg") in str(e.value)
    os.remove(d / "4.jpg")
    with pytest.raises(GNMFormatError) as e:
        root.load_trajectory("ds", "t0")
    assert str(d / "4.jpg") in str(e.value)


def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    import navwm.data.gnm as gnm

    rgb = _smooth_rgb(5, 8, 8)
    pos, yaw = _poses(5)
    calls = {"n": 0}
    real = gnm._imwrite

    def failing(path, img, params=None):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk on fire")
        real(path, img, params)

    monkeypatch.setattr(gnm, "_imwrite", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_trajectory(tmp_path, "ds", "t0", rgb, pos, yaw)
    assert not (tmp_path / "ds" / "t0").exists()
    assert os.listdir(tmp_path / "ds") == []  # the temporary sibling is cleaned up too


def test_splits_and_config_merge(tmp_path):
    write_data_config(tmp_path, {"a": {"metric_waypoint_spacing": 0.3}})
    write_data_config(tmp_path, {"b": {"metric_waypoint_spacing": 0.2}})
    cfg = yaml.safe_load((tmp_path / "data_config.yaml").read_text())
    assert cfg == {"a": {"metric_waypoint_spacing": 0.3}, "b": {"metric_waypoint_spacing": 0.2}}
    with pytest.raises(ValueError, match="metric_waypoint_spacing"):
        write_data_config(tmp_path, {"c": {"metric_waypoint_spacing": -1}})
    with pytest.raises(ValueError, match="both train and test"):
        write_splits(tmp_path, "a", ["x", "y"], ["y"])
    with pytest.raises(GNMFormatError, match="no metric_waypoint_spacing for dataset 'zzz'"):
        GNMRoot(tmp_path).spacing("zzz")
