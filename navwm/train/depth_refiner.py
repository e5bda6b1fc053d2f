"""`navwm-train-depth-refiner`: train the depth refiner (navwm.model.depth_refiner) of a NavWM checkpoint.

    navwm-train-depth-refiner --ckpt checkpoints/navwm --data data/benchmark --out runs/depth_refiner
    navwm-train-depth-refiner --ckpt checkpoints/navwm --data data/benchmark --evaluate runs/depth_refiner/final [--split seen|unseen|val]

Data: `--samples` evenly spaced samples of the TRAIN split outside the validation carve of whole
training scenes (navwm.data.validation), `--val-samples` of the carve. For each, the current frame,
the checkpoint's own world-reasoning depth of it (`Predictor.encode`, the frozen model, as at
inference) and the recorded depth (the renderer's; 0 = no hit = sky). The triples are cached once as
`OUT/cache_train.npz` / `cache_val.npz` (written whole, then renamed; a rerun reuses them).

Training: random `--crop` x `--crop` crops aligned to the coarse grid, mirrored left-right with chance
1/2; `refiner_loss` (L1 on inverse depth, on its differences, and the sky's BCE); AdamW with a
one-cycle schedule; bfloat16 autocast where the CPU has bfloat16 units. Every `--val-every` steps the
validation triples are scored (median AbsRel of depth, inverse-depth L1, sky accuracy, against the
coarse map bilinearly up-sampled). The refiner is written to `OUT/final/` (atomically) with its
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

from navwm.model.depth_refiner import DepthRefiner, DepthRefinerConfig, DepthRefinerError, inverse_depth, refiner_loss, upsample_coarse
from navwm.model.navwm import CheckpointError

METRIC_COLUMNS = ("step", "lr", "loss", "inv_l1", "grad_l1", "sky_bce", "val_absrel", "val_inv_l1", "val_sky_acc", "seconds")


@dataclass
class RefinerTrainConfig:
    samples: int = 4000
    val_samples: int = 256
    steps: int = 1500
    batch: int = 32
    crop: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    val_every: int = 250
    seed: int = 0


def refiner_samples(data: str, split: str, fc, seed: int = 0):
    """(dataset, indices) of the samples of `split` for the refiners' trainers: "train" (the seen
    families' train split outside the validation carve of whole scenes, navwm.data.validation), "val"
    (the carve) or a test group ("seen" / "unseen"); `fc` the checkpoint's FramesConfig."""
    from navwm.data.dataset import NavSampleDataset
    from navwm.data.validation import carve_validation
    from navwm.eval.offline import OfflineConfig, group_datasets

    kw = dict(context=fc.context, horizon=fc.horizon, goal_offset=OfflineConfig().goal_offset, goal_mask_prob=0.0, image_size=fc.image_size, seed=seed)
    if split in ("train", "val"):
        carve = carve_validation(data, 2, 0)
        held = {(d, t) for d, names in carve.val.items() for t in names}
        ds = NavSampleDataset(data, "train", datasets=group_datasets(data, "seen"), **kw)
        pool = np.array([k for k in range(len(ds)) if (ds.entry(k)[:2] in held) == (split == "val")], np.int64)
    elif split in ("seen", "unseen"):
        ds = NavSampleDataset(data, "test", datasets=group_datasets(data, split), **kw)
        pool = np.arange(len(ds))
    else:
        raise ValueError(f"refiner data: split must be train, val, seen or unseen, got {split!r}")
    if len(pool) == 0:
        raise ValueError(f"{data}: no {split} sample to build a refiner's data from")
    return ds, pool


def build_cache(predictor, data: str, split: str, count: int, seed: int = 0) -> dict[str, np.ndarray]:
    """(frame uint8 (S, 3, H, W), coarse depth float32 (S, r, r), recorded depth float32 (S, H, W)) of
    `count` evenly spaced samples with recorded depth: split "train" (outside the carve), "val" (the
    carve) or a test group ("seen" / "unseen")."""
    from navwm.model.warp import depth_with_sky

    ds, pool = refiner_samples(data, split, predictor.cfg.frames, seed)
    idx = pool[np.unique(np.linspace(0, len(pool) - 1, min(count, len(pool))).round().astype(int))]
    rgb, coarse, rec = [], [], []
    for i in idx:
        item = ds[int(i)]
        if not bool(item["has_depth"]):
            continue
        with torch.no_grad():
            enc = predictor.encode(item["context"], item["obs"], item["goal"])
        if enc.prior_depth is None:
            raise ValueError("depth refiner: this checkpoint's world model has no geometric prior (world_model.prior 'pixel') to refine")
        rgb.append((item["obs"].numpy() * 255).round().astype(np.uint8))
        coarse.append(enc.prior_depth[0].float().numpy())
        rec.append(depth_with_sky(item["obs_depth"][None], no_hit_is_sky=True)[0].numpy().astype(np.float32))
    if not rgb:
        raise ValueError(f"{data}: no {split} sample has recorded depth")
    return {"rgb": np.stack(rgb), "coarse": np.stack(coarse), "rec": np.stack(rec)}


def _tensors(cache: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return torch.from_numpy(cache["rgb"]).float() / 255.0, inverse_depth(torch.from_numpy(cache["coarse"])), inverse_depth(torch.from_numpy(cache["rec"]))


@torch.no_grad()
def evaluate_refiner(refiner: DepthRefiner | None, cache: dict, batch: int = 64) -> dict[str, float]:
    """Median AbsRel of depth on pixels where both the recording and the prediction have a surface,
    mean inverse-depth L1 (sky = 0), share of pixels whose sky / surface call matches the recording.
    `refiner` None scores the coarse map itself (bilinear in inverse depth, nearest for the sky)."""
    rgb, qc, qt = _tensors(cache)
    rel, l1, acc, n = [], 0.0, 0.0, 0
    for s in range(0, len(rgb), batch):
        x, c, t = rgb[s : s + batch], qc[s : s + batch], qt[s : s + batch]
        if refiner is None:
            q, sky = upsample_coarse(c, tuple(t.shape[-2:]))
            q, sky = q[:, 0], sky[:, 0] > 0
        else:
            q, logit = refiner(x, c)
            q, sky = q.float(), logit.float() > 0
        q = torch.where(sky, torch.zeros_like(q), q)
        both = (t > 0) & (q > 0)
        rel.append(((1.0 / q[both] - 1.0 / t[both]).abs() * t[both]))
        l1 += float((q - t).abs().sum())
        acc += float((sky == (t <= 0)).float().sum())
        n += t.numel()
    return {"absrel": float(torch.cat(rel).median()), "inv_l1": l1 / n, "sky_acc": acc / n}


def train_refiner(train: dict, val: dict, cfg: RefinerTrainConfig, refiner_cfg: DepthRefinerConfig, precision: str = "float32",
                  log=print, metrics_file: Path | None = None) -> tuple[DepthRefiner, dict]:  # fmt: skip
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    rgb, qc, qt = _tensors(train)
    f = refiner_cfg.image_size // refiner_cfg.coarse_size
    if cfg.crop % f or cfg.crop > refiner_cfg.image_size or cfg.crop < f:
        raise ValueError(f"depth refiner: crop {cfg.crop} must be a multiple of {f} no larger than {refiner_cfg.image_size}")
    net = DepthRefiner(refiner_cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    rows = []
    base = evaluate_refiner(None, val)
    log(f"depth refiner: coarse map on validation: {base}")
    t0 = time.perf_counter()
    cells = (refiner_cfg.image_size - cfg.crop) // f + 1
    for step in range(1, cfg.steps + 1):
        net.train()
        i = torch.randint(0, len(rgb), (cfg.batch,), generator=g)
        oy, ox = (torch.randint(0, cells, (2,), generator=g) * f).tolist()
        x = rgb[i][..., oy : oy + cfg.crop, ox : ox + cfg.crop]
        t = qt[i][..., oy : oy + cfg.crop, ox : ox + cfg.crop]
        c = qc[i][..., oy // f : (oy + cfg.crop) // f, ox // f : (ox + cfg.crop) // f]
        if bool(torch.rand(1, generator=g) < 0.5):
            x, t, c = x.flip(-1), t.flip(-1), c.flip(-1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            q, logit = net(x, c)
        loss, parts = refiner_loss(q.float(), logit.float(), t)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        row = {"step": step, "lr": sched.get_last_lr()[0], "loss": float(loss), **parts, "seconds": time.perf_counter() - t0}
        if step % cfg.val_every == 0 or step == cfg.steps:
            net.eval()
            v = evaluate_refiner(net, val)
            row.update({"val_absrel": v["absrel"], "val_inv_l1": v["inv_l1"], "val_sky_acc": v["sky_acc"]})
            log(f"step {step}/{cfg.steps} loss {float(loss):.4f} val {v} ({row['seconds']:.0f} s)")
        rows.append(row)
    net.eval()
    final = evaluate_refiner(net, val)
    if metrics_file is not None:
        with open(metrics_file, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    return net, {"val": final, "val_coarse": base, "train": asdict(cfg), "precision": precision, "seconds": time.perf_counter() - t0}


def _cache(path: Path, meta: dict, make) -> dict:
    """The triples of `path` if it was made for `meta` (checkpoint, data, split, count, seed), else made
    by `make()` and written whole, then renamed. A cache made for other settings is refused by name."""
    if path.is_file():
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        made_for = json.loads(str(data.pop("meta"))) if "meta" in data else None
        if made_for is not None and made_for != meta:
            raise ValueError(f"{path} was made for {made_for}, not {meta}: remove it or choose another --out")
        return data
    data = make()
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **data, meta=np.array(json.dumps(meta, sort_keys=True)))
    tmp.replace(path)
    return data


def refiner_parser(prog: str, doc: str, what: str, kind: str, train_cfg, ints: tuple[str, ...], net_cfg) -> argparse.ArgumentParser:
    """The arguments the refiners' trainers share: the checkpoint, data, run folder, `--evaluate` on a
    split, the integer fields `ints` and the learning rate of `train_cfg` (a dataclass of defaults), the
    network's width and depth (`net_cfg`'s class defaults), the training precision and threads."""
    p = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help=f"the NavWM checkpoint folder whose {what} is refined")
    p.add_argument("--data", required=True, help="GNM root")
    p.add_argument("--out", help="run folder: caches, metrics.csv, final/")
    p.add_argument("--evaluate", metavar="REFINER", help=f"only score this {kind} folder on --split")
    p.add_argument("--split", default="val", choices=("val", "seen", "unseen"))
    for name in ints:
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(train_cfg, name))
    p.add_argument("--lr", type=float, default=train_cfg.lr)
    p.add_argument("--channels", type=int, default=net_cfg.channels)
    p.add_argument("--blocks", type=int, default=net_cfg.blocks)
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"), help="training; default: bfloat16 where the CPU has bfloat16 units")
    p.add_argument("--threads", type=int, default=1)
    return p


def run_refiner_cli(p: argparse.ArgumentParser, argv, run, errors: tuple[type[BaseException], ...]) -> None:
    """Parse `argv`, set the threads, `run(p, args)`; the errors named (and bad values / files) exit 2 in one line."""
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    try:
        run(p, a)
    except (CheckpointError, ValueError, OSError, *errors) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")


def main(argv: list[str] | None = None) -> None:
    p = refiner_parser("navwm-train-depth-refiner", __doc__, "world-reasoning depth", "depth-refiner", RefinerTrainConfig(),
                       ("samples", "val_samples", "steps", "batch", "crop", "val_every", "seed"), DepthRefinerConfig)  # fmt: skip
    run_refiner_cli(p, argv, _run, (DepthRefinerError,))


def _run(p: argparse.ArgumentParser, a) -> None:
    from navwm.inference import Predictor, default_precision

    pred = Predictor.from_pretrained(a.ckpt, precision="float32")
    pred.model.attach_depth_refiner(None)  # the coarse map is what is refined, whatever the folder holds
    if a.evaluate:
        ref = DepthRefiner.from_pretrained(a.evaluate)
        cache = build_cache(pred, a.data, a.split, a.val_samples if a.split == "val" else a.samples, a.seed)
        print(json.dumps({"split": a.split, "samples": int(len(cache["rgb"])), "coarse": evaluate_refiner(None, cache),
                          "refined": evaluate_refiner(ref, cache)}, indent=1))  # fmt: skip
        return
    if not a.out:
        p.error("--out is required to train")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = RefinerTrainConfig(samples=a.samples, val_samples=a.val_samples, steps=a.steps, batch=a.batch, crop=a.crop, lr=a.lr,
                             val_every=a.val_every, seed=a.seed)  # fmt: skip
    fc = pred.cfg.frames
    rcfg = DepthRefinerConfig(image_size=fc.image_size, coarse_size=pred.cfg.reasoning_size, channels=a.channels, blocks=a.blocks)
    t0 = time.perf_counter()
    meta = lambda split, count: {"ckpt": str(a.ckpt), "data": str(a.data), "split": split, "count": count, "seed": cfg.seed}  # noqa: E731
    train = _cache(out / "cache_train.npz", meta("train", cfg.samples), lambda: build_cache(pred, a.data, "train", cfg.samples, cfg.seed))
    val = _cache(out / "cache_val.npz", meta("val", cfg.val_samples), lambda: build_cache(pred, a.data, "val", cfg.val_samples, cfg.seed))
    print(f"navwm-train-depth-refiner: {len(train['rgb'])} training / {len(val['rgb'])} validation frames ({time.perf_counter() - t0:.0f} s)")
    precision = a.precision or default_precision()
    net, metrics = train_refiner(train, val, cfg, rcfg, precision, metrics_file=out / "metrics.csv")
    metrics.update({"ckpt": str(a.ckpt), "data": str(a.data), "train_frames": int(len(train["rgb"])), "val_frames": int(len(val["rgb"]))})
    print(net.save_pretrained(out / "final", metrics=metrics))


if __name__ == "__main__":
    main()
