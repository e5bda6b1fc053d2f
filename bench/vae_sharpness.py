"""How sharp the KL autoencoder decodes (issue 13, "a sharper decoder"): VAE recipes side by side.

    python bench/vae_sharpness.py --vae shipped=checkpoints/navwm a=runs/vae_sharp/a_base/final \
        b=runs/vae_sharp/b_lap1/final c=runs/vae_sharp/c_gan05/final d=runs/vae_sharp/d_dec2/final \
        [--samples 64] [--time-steps 5] [--out runs/vae_sharp/bench.json]

The candidates (issue 13), each `navwm-train-vae --data data/benchmark --steps 500 --batch 32
--lr 1e-3 --seed 0 --threads 1` plus: a (nothing: the shipped recipe), b `--lap-weight 1.0`, c
`--adv-weight 0.5 --adv-start 200`, d `--decoder-res-blocks 2`.

For each VAE (a VAE checkpoint folder, a NavWM checkpoint folder whose VAE is used, or a training
run's `last/` checkpoint, whose EMA weights are used: the run's curve at that step), on the
seen and unseen test samples of navwm-eval (evenly spaced, as bench/foresight_prior.py):

    frames   the current frame and its N future frames, encoded (posterior mode) and decoded:
             PSNR / SSIM against them and the sharpness ratio (image-gradient energy of the
             reconstructions / of the frames, navwm.eval.metrics.sharpness_ratio; 1 = as detailed)
    warped   the current frame forward-warped by its recorded depth to the pose at t+N
             (navwm.model.warp.warp_image, holes pull-push filled: the world model's pixel prior),
             encoded and decoded: the same three figures against the warped frame (what the CDiT,
             which imagines VAE latents, can give back of the prior it is shown)

and the wall time of a training step: `s/step run` is the median over the run's metrics CSV
(batch / samples_per_s of each logged interval; machine load included), `s/step bench` a forward
+ backward + AdamW step at batch 32 of a fresh model of the same recipe (config.json and the
adversarial config of train_info.json), the recipes interleaved in this process (`--time-steps`).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

from benchutil import named_folders


def load_any_vae(folder: str):
    """(KLAutoencoder, adversarial config dict or None) of a VAE, NavWM or trainer last/ folder."""
    from navwm.train.vae import VAE_TYPE, load_vae

    cfg = json.loads((Path(folder) / "config.json").read_text())
    if cfg.get("type") == VAE_TYPE and (Path(folder) / "ema.safetensors").is_file():  # a run's last/
        from safetensors.torch import load_file

        from navwm.model.vae import KLAutoencoder, VAEConfig

        vae = KLAutoencoder(VAEConfig(**{k: v for k, v in cfg.items() if k not in ("type", "version")}))
        ema = load_file(str(Path(folder) / "ema.safetensors"))
        vae.load_state_dict({k.removeprefix("vae."): v for k, v in ema.items() if k.startswith("vae.")}, strict=True)
        return vae.eval(), None
    if cfg.get("type") == VAE_TYPE:
        info = Path(folder) / "train_info.json"
        adv = json.loads(info.read_text()).get("adversarial") if info.is_file() else None
        return load_vae(folder), adv
    from navwm.model.navwm import NavWM

    return NavWM.from_pretrained(folder).vae.float().eval(), None


def _train_info(folder: str) -> dict:
    p = Path(folder) / "train_info.json"
    return json.loads(p.read_text()) if p.is_file() else {}


def run_seconds_per_step(folder: str) -> float:
    """Median batch / samples_per_s over the logged intervals of the run that exported `folder`."""
    p, info = Path(folder).parent / "metrics_stage1.csv", _train_info(folder)
    if not p.is_file() or "train" not in info:
        return float("nan")
    batch = info["train"]["batch_size"]
    rates = [float(r["samples_per_s"]) for r in csv.DictReader(p.open()) if r.get("samples_per_s")]
    return batch / statistics.median(rates) if rates else float("nan")


def bench_seconds_per_step(vaes: dict, rounds: int, batch: int = 32) -> dict[str, float]:
    """Median wall time of one training step per recipe, the recipes interleaved round by round."""
    import torch

    from navwm.model.vae import KLAutoencoder
    from navwm.train.vae import AdversarialConfig, VAETrainable

    x = torch.rand(batch, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    models = {}
    for name, (vae, adv) in vaes.items():
        torch.manual_seed(0)
        # start=0: time the step with its adversarial part (the warm-up steps cost what recipe a does).
        adv_cfg = AdversarialConfig(**{**adv, "start": 0}) if adv else None
        t = VAETrainable(KLAutoencoder(vae.config), adv_cfg).train()
        models[name] = (t, torch.optim.AdamW(t.parameters(), lr=1e-4))
    times: dict[str, list[float]] = {n: [] for n in models}
    for r in range(rounds + 1):
        for name, (t, opt) in models.items():
            t0 = time.perf_counter()
            loss, _ = t({"images": x, "seed": torch.tensor(r)})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if r > 0:  # the first round warms up oneDNN
                times[name].append(time.perf_counter() - t0)
    return {n: statistics.median(v) for n, v in times.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vae", nargs="+", required=True, help="NAME=FOLDER (a VAE checkpoint or a NavWM checkpoint)")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--groups", default="seen,unseen")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--preset", default="default", help="preset giving context, horizon, image size and field of view")
    p.add_argument("--time-steps", type=int, default=0, help="interleaved timing rounds of a training step (0 = skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    a = p.parse_args()
    import torch

    from navwm.camera import CameraIntrinsics
    from navwm.data.dataset import NavSampleDataset
    from navwm.eval import metrics
    from navwm.eval.offline import OfflineConfig, _u8, group_datasets
    from navwm.model.config import preset
    from navwm.model.warp import depth_with_sky, warp_image

    torch.set_num_threads(a.threads)
    vaes = {}
    for name, folder in named_folders(a.vae, "bench/vae_sharpness.py", "--vae"):
        vaes[name] = (*load_any_vae(folder), folder)
    fc = preset(a.preset).frames
    m, n, size = fc.context, fc.horizon, fc.image_size
    f = size / (2.0 * math.tan(math.radians(fc.hfov_deg) / 2.0))  # as NavWM.intrinsics
    k = CameraIntrinsics(width=size, height=size, fx=f, fy=f, cx=size / 2, cy=size / 2)

    @torch.no_grad()
    def round_trip(vae, frames: np.ndarray) -> np.ndarray:  # (F, S, S, 3) uint8 -> the same, decoded
        out = []
        for i in range(0, len(frames), 64):
            x = torch.from_numpy(frames[i : i + 64]).permute(0, 3, 1, 2).float() / 255.0
            out.append(_u8(vae.decode(vae.encode(x).mode())))
        return np.concatenate(out)

    results: dict = {"groups": {}}
    for group in a.groups.split(","):
        names = group_datasets(a.data, group)
        ds = NavSampleDataset(a.data, "test", datasets=names, context=m, horizon=n, goal_offset=OfflineConfig().goal_offset,
                              goal_mask_prob=0.0, image_size=size, seed=a.seed)  # fmt: skip
        idx = np.unique(np.linspace(0, len(ds) - 1, min(a.samples, len(ds))).round().astype(int))
        real, warped = [], []
        for i in idx:
            item = ds[int(i)]
            real.append(np.concatenate([_u8(item["obs"])[None], _u8(item["future"])]))  # (1 + N, S, S, 3)
            if bool(item["has_depth"]):
                sp = float(item["spacing"])
                rel = (item["waypoints"][-1] * torch.tensor([sp, sp, 1.0]))[None]  # (1, 3) metres, the pose at t+N
                d = depth_with_sky(item["obs_depth"][None], no_hit_is_sky=True)
                warped.append(_u8(warp_image(item["obs"][None], d, rel, k).warped)[0])
        frames, warp = np.concatenate(real), np.stack(warped)
        rows = {}
        for name, (vae, _, _) in vaes.items():
            rec, rec_w = round_trip(vae, frames), round_trip(vae, warp)
            rows[name] = {
                "frames": {"psnr": float(np.mean(metrics.psnr(rec, frames))), "ssim": float(np.mean(metrics.ssim(rec, frames))),
                           "sharpness": metrics.sharpness_ratio(rec, frames)},
                "warped": {"psnr": float(np.mean(metrics.psnr(rec_w, warp))), "ssim": float(np.mean(metrics.ssim(rec_w, warp))),
                           "sharpness": metrics.sharpness_ratio(rec_w, warp)},
            }  # fmt: skip
        results["groups"][group] = {"samples": int(len(idx)), "frames": int(len(frames)), "warped": int(len(warp)), "rows": rows}
    # Only VAEs exported by a training run are timed (a NavWM checkpoint's or a snapshot's recipe is one of theirs).
    timed = {nm: v[:2] for nm, v in vaes.items() if "train" in _train_info(v[2])}
    timing = bench_seconds_per_step(timed, a.time_steps) if a.time_steps and timed else {}
    results["seconds_per_step"] = {nm: {"run": run_seconds_per_step(v[2]), "bench": timing.get(nm, float("nan"))} for nm, v in vaes.items()}
    results["parameters"] = {nm: int(sum(p.numel() for p in v[0].parameters())) for nm, v in vaes.items()}

    groups = list(results["groups"])
    counts = ", ".join(f"{g}: {results['groups'][g]['samples']} samples" for g in groups)
    print(f"\nVAE round trips (posterior mode), {counts}; PSNR dB / SSIM / sharpness ratio")
    head = "| VAE | params | " + " | ".join(f"{g} frames | {g} warped" for g in groups) + " | s/step run | s/step bench |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name in vaes:
        cells = []
        for g in groups:
            for kind in ("frames", "warped"):
                r = results["groups"][g]["rows"][name][kind]
                cells.append(f"{r['psnr']:.2f} / {r['ssim']:.3f} / {r['sharpness']:.2f}")
        t = results["seconds_per_step"][name]
        print(f"| {name} | {results['parameters'][name] / 1e6:.2f}M | " + " | ".join(cells) + f" | {t['run']:.2f} | {t['bench']:.2f} |")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(results, indent=1))
        print(f"\nbench/vae_sharpness.py: -> {a.out}")


if __name__ == "__main__":
    main()
