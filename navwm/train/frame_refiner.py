"""`navwm-train-frame-refiner`: train the frame refiner (navwm.model.frame_refiner) of a NavWM checkpoint.

    navwm-train-frame-refiner --ckpt checkpoints/navwm --data data/benchmark --out runs/frame_refiner
    navwm-train-frame-refiner --ckpt runs/recipe/navwm/stage2/final --depth-refiner runs/recipe/depth_refiner/final ...
    navwm-train-frame-refiner --ckpt checkpoints/navwm --data data/benchmark --evaluate runs/frame_refiner/final [--split seen|unseen|val]

Data: `--samples` evenly spaced samples of the TRAIN split outside the validation carve of whole
training scenes (navwm.data.validation), `--val-samples` of the carve. For each, the checkpoint (with
its depth refiner, as shipped; without any frame refiner) imagines the frames t+1..t+N of the RECORDED
path, seeded as navwm-eval seeds them, and the frames the user would see are kept with the prior's
visibility and depth at each pose, beside the real future frames. They are cached once as
`OUT/cache_train.npz` / `cache_val.npz` (written whole, then renamed; a rerun reuses them, and a cache
made for other settings is refused by name).

Training: whole frames, mirrored left-right with chance 1/2; `frame_refiner_loss` (L1 on pixels, and on
the square roots of local gradient energy: the detail of each neighbourhood); AdamW with a one-cycle schedule; bfloat16 autocast where the CPU has
bfloat16 units. Every `--val-every` steps the validation frames are scored (`evaluate_frames`: PSNR,
SSIM and the sharpness ratio at each step ahead, and where the gradient energy the refiner adds lands:
on the real frame's edges or off them). The refiner is written to `OUT/final/` (atomically) with its
metrics; the run is minutes long, so it is not resumable: a killed run leaves no `final/`.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from navwm.model.depth_refiner import DepthRefinerError
from navwm.model.frame_refiner import MODES, FrameRefiner, FrameRefinerConfig, FrameRefinerError, frame_refiner_loss, refiner_inputs
from navwm.train.depth_refiner import _cache, refiner_parser, refiner_samples, run_refiner_cli

METRIC_COLUMNS = ("step", "lr", "loss", "l1", "grad_l1", "energy_l1", "val_psnr", "val_ssim", "val_sharpness", "val_on_edges", "val_off_edges", "seconds")
EDGE_QUANTILE = 0.8  # a real frame's edge pixels: its top 20 % of gradient magnitude (as bench/warp_resample.py)


@dataclass
class FrameRefinerTrainConfig:
    samples: int = 2400  # the shipped refiner's (the design runs of the nineteenth stop: 1200)
    val_samples: int = 128
    steps: int = 4000
    batch: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    grad_weight: float = 0.0
    energy_weight: float = 1.0
    energy_window: int = 5
    val_every: int = 1000
    seed: int = 0

    def __post_init__(self):
        for name in ("samples", "val_samples", "steps", "batch", "val_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"frame refiner: {name} must be >= 1, got {getattr(self, name)}")
        if self.energy_window < 1 or self.energy_window % 2 == 0:
            raise ValueError(f"frame refiner: energy_window must be an odd number of pixels >= 1, got {self.energy_window}")
        if min(self.lr, self.grad_weight, self.energy_weight) < 0 or self.lr == 0:
            raise ValueError(f"frame refiner: lr must be > 0 and the loss weights >= 0, got lr {self.lr}, "
                             f"grad_weight {self.grad_weight}, energy_weight {self.energy_weight}")


def build_cache(predictor, data: str, split: str, count: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`count` evenly spaced samples of `split` -> shown frames uint8 (S, N, 3, H, W) as the user sees
    them without a frame refiner, the prior's visibility bool (S, N, 1, H, W) and depth at each pose
    float16 (S, N, 1, H, W) (inf = sky, 0 = hole), the real future frames uint8 (S, N, 3, H, W)."""
    from navwm.eval.offline import _u8

    if predictor.frame_refiner is not None:
        raise ValueError("frame refiner: build the data with the predictor's frame refiner detached")
    if not predictor.cfg.world_model.composite:
        raise ValueError("frame refiner: this checkpoint's world model does not composite with a geometric prior")
    ds, pool = refiner_samples(data, split, predictor.cfg.frames, seed)
    idx = pool[np.unique(np.linspace(0, len(pool) - 1, min(count, len(pool))).round().astype(int))]
    shown, vis, depth, real = [], [], [], []
    for i in idx:
        item = ds[int(i)]
        with torch.no_grad():
            enc = predictor.encode(item["context"], item["obs"], item["goal"])
            gen = torch.Generator(device=predictor.device).manual_seed(seed + int(i))  # navwm-eval's seeds
            lat, prior = predictor.imagine_latents(enc, item["waypoints"][None, None], float(item["spacing"]), generator=gen)
            frames = predictor.render_imagined(lat[0, 0], prior)[0]  # (N, H, W, 3) uint8
        shown.append(frames.transpose(0, 3, 1, 2))
        vis.append(prior.visible.bool().cpu().numpy())
        depth.append(prior.depth.float().cpu().numpy().astype(np.float16))
        real.append(_u8(item["future"]).transpose(0, 3, 1, 2))
    return {"shown": np.stack(shown), "visible": np.stack(vis), "depth": np.stack(depth), "real": np.stack(real)}


def _flat(cache: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cache's frames as (F, ...) float tensors: shown, visible, depth, real."""
    f = lambda k: torch.from_numpy(np.ascontiguousarray(cache[k])).flatten(0, 1)  # noqa: E731
    return f("shown").float() / 255.0, f("visible").float(), f("depth").float(), f("real").float() / 255.0


@torch.no_grad()
def refine_frames(refiner: FrameRefiner | None, cache: dict, batch: int = 64, precision: str = "float32") -> np.ndarray:
    """The cache's shown frames refined by `refiner` (None: as shown) -> uint8 (S, N, H, W, 3)."""
    s, n = cache["shown"].shape[:2]
    if refiner is None:
        return cache["shown"].transpose(0, 1, 3, 4, 2)
    shown, vis, depth, _ = _flat(cache)
    out = []
    for b in range(0, len(shown), batch):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            y = refiner.refine(shown[b : b + batch], vis[b : b + batch], depth[b : b + batch])
        out.append((y * 255.0 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).numpy())
    return np.concatenate(out).reshape(s, n, *out[0].shape[1:])


def evaluate_frames(frames: np.ndarray, real: np.ndarray, base: np.ndarray | None = None) -> dict:
    """frames, real (and the frames before refining, base) uint8 (S, N, H, W, 3) -> PSNR, SSIM and the
    sharpness ratio at each step ahead, and at the last step the gradient energy added over `base` on
    the real frames' edge pixels (their top 20 %) and off them, as shares of the real frames' energy
    (an unsharp mask adds about as much off as on: docs/history.md, eighteenth stop)."""
    from navwm.eval import metrics

    n = frames.shape[1]
    out = {
        "psnr": [float(np.mean(metrics.psnr(frames[:, k], real[:, k]))) for k in range(n)],
        "ssim": [float(np.mean(metrics.ssim(frames[:, k], real[:, k]))) for k in range(n)],
        "sharpness": [metrics.sharpness_ratio(frames[:, k], real[:, k]) for k in range(n)],
    }
    if base is not None:
        e_real, e, e0 = (metrics.gradient_energy_map(f[:, -1]) for f in (real, frames, base))
        edge = e_real > np.quantile(e_real, EDGE_QUANTILE, axis=(1, 2), keepdims=True)
        out["added_on_edges"] = float(((e - e0) * edge).sum() / e_real.sum())
        out["added_off_edges"] = float(((e - e0) * ~edge).sum() / e_real.sum())
    return out


def _real(cache: dict) -> np.ndarray:
    return cache["real"].transpose(0, 1, 3, 4, 2)


def train_frame_refiner(train: dict, val: dict, cfg: FrameRefinerTrainConfig, refiner_cfg: FrameRefinerConfig, precision: str = "float32",
                        log=print, metrics_file: Path | None = None) -> tuple[FrameRefiner, dict]:  # fmt: skip
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    shown, vis, depth, real = _flat(train)
    if shown.shape[-1] != refiner_cfg.image_size:
        raise ValueError(f"frame refiner: the cached frames are {shown.shape[-1]} wide, the refiner is for {refiner_cfg.image_size}")
    x_all = refiner_inputs(shown, vis, depth)  # (F, 6, H, W)
    net = FrameRefiner(refiner_cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    rows = []
    val_real, val_base = _real(val), refine_frames(None, val)
    base = evaluate_frames(val_base, val_real)
    log(f"frame refiner: shown frames on validation: PSNR {base['psnr'][-1]:.2f} SSIM {base['ssim'][-1]:.3f} sharpness {base['sharpness'][-1]:.3f} (t+{len(base['psnr'])})")
    t0 = time.perf_counter()
    for step in range(1, cfg.steps + 1):
        net.train()
        i = torch.randint(0, len(x_all), (cfg.batch,), generator=g)
        x, s, t = x_all[i], shown[i], real[i]
        if bool(torch.rand(1, generator=g) < 0.5):
            x, s, t = x.flip(-1), s.flip(-1), t.flip(-1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            r = net(x)
        loss, parts = frame_refiner_loss((s + r.float()).clamp(0.0, 1.0), t, cfg.grad_weight, cfg.energy_weight, cfg.energy_window)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        row = {"step": step, "lr": sched.get_last_lr()[0], "loss": float(loss.detach()), **parts, "seconds": time.perf_counter() - t0}
        if step % cfg.val_every == 0 or step == cfg.steps:
            net.eval()
            v = evaluate_frames(refine_frames(net, val, precision=precision), val_real, val_base)
            row.update(val_psnr=v["psnr"][-1], val_ssim=v["ssim"][-1], val_sharpness=v["sharpness"][-1],
                       val_on_edges=v["added_on_edges"], val_off_edges=v["added_off_edges"])  # fmt: skip
            log(f"step {step}/{cfg.steps} loss {row['loss']:.4f} val t+4 PSNR {v['psnr'][-1]:.2f} SSIM {v['ssim'][-1]:.3f} sharpness "
                f"{v['sharpness'][-1]:.3f} added on/off edges {v['added_on_edges']:+.3f}/{v['added_off_edges']:+.3f} ({row['seconds']:.0f} s)")  # fmt: skip
        rows.append(row)
    net.eval()
    final = evaluate_frames(refine_frames(net, val, precision=precision), val_real, val_base)
    if metrics_file is not None:
        with open(metrics_file, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    return net, {"val": final, "val_shown": base, "train": asdict(cfg), "precision": precision, "seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> None:
    d = FrameRefinerTrainConfig()
    p = refiner_parser("navwm-train-frame-refiner", __doc__, "shown frames' detail", "frame-refiner", d,
                       ("samples", "val_samples", "steps", "batch", "energy_window", "val_every", "seed"), FrameRefinerConfig)  # fmt: skip
    p.add_argument("--grad-weight", type=float, default=d.grad_weight)
    p.add_argument("--energy-weight", type=float, default=d.energy_weight)
    p.add_argument("--mode", default=FrameRefinerConfig.mode, choices=MODES)
    p.add_argument("--depth-refiner", metavar="DIR", help="warp by this depth refiner (default: the one in --ckpt's depth_refiner/, if any)")
    p.add_argument("--cache-precision", default="float32", choices=("float32", "bfloat16"),
                   help="the precision the checkpoint imagines the cached frames at (the report's is float32)")
    run_refiner_cli(p, argv, _run, (FrameRefinerError, DepthRefinerError))


def _run(p: argparse.ArgumentParser, a) -> None:
    from navwm.inference import Predictor, default_precision

    cfg = FrameRefinerTrainConfig(samples=a.samples, val_samples=a.val_samples, steps=a.steps, batch=a.batch, lr=a.lr, grad_weight=a.grad_weight,
                                  energy_weight=a.energy_weight, energy_window=a.energy_window, val_every=a.val_every, seed=a.seed)  # fmt: skip
    pred = Predictor.from_pretrained(a.ckpt, precision=a.cache_precision)
    pred.attach_frame_refiner(None)  # the composite itself is what is refined, whatever the folder holds
    if a.depth_refiner:
        from navwm.model.depth_refiner import DepthRefiner

        pred.model.attach_depth_refiner(DepthRefiner.from_pretrained(a.depth_refiner))
    meta = lambda split, count: {"ckpt": str(a.ckpt), "data": str(a.data), "split": split, "count": count, "seed": a.seed,  # noqa: E731
                                 "precision": a.cache_precision, **({"depth_refiner": str(a.depth_refiner)} if a.depth_refiner else {})}
    if a.evaluate:
        ref = FrameRefiner.from_pretrained(a.evaluate)
        count = a.val_samples if a.split == "val" else a.samples
        if a.out:
            cache = _cache(Path(a.out) / f"cache_{a.split}.npz", meta(a.split, count), lambda: build_cache(pred, a.data, a.split, count, a.seed))
        else:
            cache = build_cache(pred, a.data, a.split, count, a.seed)
        base = refine_frames(None, cache)
        print(json.dumps({"split": a.split, "samples": int(len(cache["shown"])), "shown": evaluate_frames(base, _real(cache)),
                          "refined": evaluate_frames(refine_frames(ref, cache), _real(cache), base)}, indent=1))  # fmt: skip
        return
    if not a.out:
        p.error("--out is required to train")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rcfg = FrameRefinerConfig(image_size=pred.cfg.frames.image_size, channels=a.channels, blocks=a.blocks, mode=a.mode)
    t0 = time.perf_counter()
    train = _cache(out / "cache_train.npz", meta("train", cfg.samples), lambda: build_cache(pred, a.data, "train", cfg.samples, cfg.seed))
    val = _cache(out / "cache_val.npz", meta("val", cfg.val_samples), lambda: build_cache(pred, a.data, "val", cfg.val_samples, cfg.seed))
    print(f"navwm-train-frame-refiner: {train['shown'].shape[0]} training / {val['shown'].shape[0]} validation samples ({time.perf_counter() - t0:.0f} s)")
    precision = a.precision or default_precision()
    net, metrics = train_frame_refiner(train, val, cfg, rcfg, precision, metrics_file=out / "metrics.csv")
    metrics.update({"ckpt": str(a.ckpt), "data": str(a.data), "train_samples": int(train["shown"].shape[0]), "val_samples": int(val["shown"].shape[0])})
    print(net.save_pretrained(out / "final", metrics=metrics))


if __name__ == "__main__":
    main()
