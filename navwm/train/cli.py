"""Console entry points of the training pipeline.

    navwm-train-vae      train the KL autoencoder on the train-split frames of a GNM root
    navwm-cache-latents  encode every frame of a GNM root once (latents + reasoning targets)
    navwm-train          NavWM stage 1 or 2; `torchrun --nproc_per_node R -m navwm.train.cli ...`
                         (or `torchrun ... $(which navwm-train)`) runs the same code on R ranks.
                         `--head` picks the proposal head; `--baseline` sets a head and the
                         ablations of the paper's baselines (see BASELINES), so every baseline is
                         the same model and loop under another config. `--mixture FILE` trains
                         on a weighted mixture of GNM roots (navwm.train.mixture) instead of --data;
                         `--semantic-mode features` makes the semantic target navwm-label's
                         feature maps (MSE) instead of the benchmark's class ids.

Every command resumes from its run folder after a kill and prints progress with tqdm.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np
import torch

from navwm.constants import NUM_SEMANTIC_CLASSES
from navwm.data.labels import DEFAULT_FEATURE_CHANNELS
from navwm.model.config import PROPOSAL_HEADS, preset, without_prior
from navwm.model.heads import build_anchor_codebook
from navwm.model.navwm import STATS_NAME, NavWM
from navwm.train.data import SyntheticLatentSource
from navwm.train.trainer import TrainConfig, Trainer, has_checkpoint


def _threads(n: int) -> None:
    if n > 0:
        torch.set_num_threads(n)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, required=True, help="total optimisation steps of this run")
    p.add_argument("--batch", type=int, default=32, help="global batch size (split over torchrun ranks)")
    p.add_argument("--lr", type=float, default=5e-4, help="peak learning rate of the warm-up + cosine schedule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=200)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--stop-after", type=int, default=None, help="checkpoint and stop once this many steps are done (resume later)")
    p.add_argument("--snapshot-at", type=int, nargs="*", default=[], help="also export the EMA weights as <run>/step<n> at these steps (equal-budget ablations)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0: torch default)")
    p.add_argument("--precision", default="float32", choices=("float32", "bfloat16"),
                   help="bfloat16: forward + loss under a bfloat16 autocast (weights, optimiser, EMA stay float32)")
    p.add_argument("--compile", action="store_true", help="torch.compile the forward (minutes of compile at the first step, then a faster step)")


def build_source(data: str | None, cfg, split: str, cache: str | None, seed: int, mixture: str | None = None):
    """`synthetic:N` (tests, benchmarks), a GNM root with its latent cache, or a mixture file."""
    if mixture is not None:
        if data is not None or cache is not None:
            raise SystemExit("navwm-train: --mixture names its roots and caches itself; drop --data / --cache")
        from navwm.train.mixture import MixtureError, build_mixture_source

        try:
            source = build_mixture_source(mixture, cfg, seed=seed)
        except MixtureError as e:
            raise SystemExit(f"navwm-train: {e}") from e
        if int(os.environ.get("RANK", "0")) == 0:
            for row in source.describe():
                print(f"navwm-train: mixture member {row['member']}: {row['samples']} samples, {row['per_epoch']} per epoch "
                      f"(weight {row['weight']}), spacing {row['datasets']}")  # fmt: skip
        return source
    if data is None:
        raise SystemExit("navwm-train: give --data (a GNM root or synthetic:N) or --mixture FILE")
    if data.startswith("synthetic:"):
        return SyntheticLatentSource(cfg, int(data.split(":", 1)[1]), seed=seed)
    from navwm.train.latents import LatentNavDataset  # imports the data stack only when needed

    if cache is None:
        raise SystemExit("navwm-train: --cache is required with a GNM --data root (see navwm-cache-latents)")
    return LatentNavDataset(data, cache, split=split, config=cfg, seed=seed)


# The paper's baselines (Tables 1, 2, 4) as configs of the one NavWM:
#   vint   GNM/ViNT-like: one deterministic trajectory (regression head), no world reasoning, no
#          world model -- a reactive policy, as ViNT is
#   nomad  NoMaD-like: sampled diffusion-policy candidates, no world reasoning, no world model
#          (the paper's NoMaD row; `--head diffusion` alone keeps the world model, for Table 4)
#   gmm    Table 4's GMM head inside the full NavWM (reasoning + world model), so it can be scored
#          with and without world-model planning like the anchor head
BASELINES = {
    "vint": {"head": "regression", "reasoning": False, "world_model": False},
    "nomad": {"head": "diffusion", "reasoning": False, "world_model": False},
    "gmm": {"head": "gmm", "reasoning": True, "world_model": True},
}


def stage1_overrides(a: argparse.Namespace) -> dict:
    """`preset` overrides (sub-configs) for the stage-1 model from the CLI flags: head, baseline, ablations."""
    cfg0 = preset(a.preset)
    head, reasoning, world_model = a.head, not a.no_reasoning, not a.no_world_model
    if a.baseline:
        b = BASELINES[a.baseline]
        if a.head and a.head != b["head"]:
            raise SystemExit(f"navwm-train: --baseline {a.baseline} uses the {b['head']} head, not --head {a.head}")
        if a.no_trajectory:
            raise SystemExit(f"navwm-train: --baseline {a.baseline} is a trajectory baseline; it cannot drop action prediction")
        head, reasoning, world_model = b["head"], reasoning and b["reasoning"], world_model and b["world_model"]
    head = head or cfg0.trajectory.head
    k = a.num_anchors or (1 if head == "regression" else cfg0.trajectory.num_anchors)
    over = {"trajectory": dataclasses.replace(cfg0.trajectory, enabled=not a.no_trajectory, head=head, num_anchors=k,
                                              goal_head=bool(getattr(a, "goal_head", False)),
                                              targets=getattr(a, "targets", None) or cfg0.trajectory.targets)}  # fmt: skip
    mode = getattr(a, "semantic_mode", None) or cfg0.reasoning.semantic_mode
    channels = getattr(a, "semantic_channels", None)
    if channels is not None and mode != "features":
        raise SystemExit("navwm-train: --semantic-channels goes with --semantic-mode features (class mode has one channel per class)")
    if mode == "features":
        channels = channels or DEFAULT_FEATURE_CHANNELS
    elif mode == cfg0.reasoning.semantic_mode:
        channels = cfg0.reasoning.semantic_channels
    else:  # classes on a features preset (none ships one): one channel per benchmark class
        channels = NUM_SEMANTIC_CLASSES
    if not reasoning or mode != cfg0.reasoning.semantic_mode or channels != cfg0.reasoning.semantic_channels:
        over["reasoning"] = dataclasses.replace(cfg0.reasoning, enabled=reasoning, semantic_mode=mode, semantic_channels=channels)
    fusion = getattr(a, "goal_fusion", None)
    if fusion and fusion != cfg0.backbone.goal_fusion:
        over["backbone"] = dataclasses.replace(cfg0.backbone, goal_fusion=fusion)
    if not world_model:
        over["world_model"] = dataclasses.replace(cfg0.world_model, enabled=False)
    elif not reasoning or getattr(a, "prior", None) == "none":
        # Nothing predicts the depth the geometric prior warps by without world reasoning: the
        # ablation's CDiT keeps the current frame's latent and the pooled ray field (issue 13).
        over["world_model"] = without_prior(cfg0.world_model, cfg0.vae.latent_channels)
    return over


def train_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="navwm-train", description="Train NavWM (stage 1: joint; stage 2: CDiT on predicted trajectories).")
    p.add_argument("--preset", default="default", choices=("tiny", "default"))
    p.add_argument("--out", required=True, help="run folder; stage k lives in <out>/stage<k>")
    p.add_argument("--stage", type=int, default=1, choices=(1, 2))
    p.add_argument("--data", default=None, help="GNM root (e.g. data/benchmark) or synthetic:N (or --mixture)")
    p.add_argument("--mixture", default=None, help="mixture file (YAML / JSON) of GNM roots, weights and roles, instead of --data")
    p.add_argument("--cache", default=None, help="latent cache folder made by navwm-cache-latents")
    p.add_argument("--vae", default=None, help="VAE checkpoint folder (stage 1; its config and weights go into the model)")
    p.add_argument("--init", default=None, help="stage 2: NavWM checkpoint to start from (default <out>/stage1/final)")
    p.add_argument("--num-anchors", type=int, default=None, help="K candidates: anchors / mixture components / diffusion samples (regression: 1)")
    p.add_argument("--head", default=None, choices=PROPOSAL_HEADS,
                   help="trajectory proposal head: anchor (the paper's, default), gmm, diffusion (NoMaD-like, sampled), regression (ViNT-like, K=1)")
    p.add_argument("--baseline", default=None, choices=tuple(BASELINES),
                   help="a paper baseline = head + ablations: vint = regression head, no world reasoning, no world model; "
                        "nomad = diffusion head, no world reasoning, no world model; gmm = gmm head in the full NavWM")
    p.add_argument("--no-reasoning", action="store_true", help="ablation: without latent world reasoning (and so without the geometric prior)")
    p.add_argument("--prior", default=None, choices=("pixel", "none"),
                   help="the world model's geometric prior (default: the preset's, pixel); none = the CDiT without the depth warp")
    p.add_argument("--semantic-mode", default=None, choices=("classes", "features"),
                   help="semantic target of world reasoning: classes (exact benchmark ids, CE; the presets') or features "
                        "(navwm-label's SAM feature maps, MSE; trajectories without them are masked)")
    p.add_argument("--semantic-channels", type=int, default=None,
                   help=f"with --semantic-mode features: channels of the feature maps (navwm-label --channels; default {DEFAULT_FEATURE_CHANNELS})")
    p.add_argument("--goal-near-share", type=float, default=None,
                   help="stage 1: share of training goals drawn within 12 frames (FrameConfig.goal_near_share; default 0: uniform over the range)")
    p.add_argument("--goal-fusion", default=None, choices=("late", "early"),
                   help="stage 1: how the goal frame enters the backbone (late: its own tokens, the paper's; early: ViNT's fusion with the current frame; issue 14)")
    p.add_argument("--goal-head", action="store_true",
                   help="stage 1: train the goal head (where the goal frame is and how many steps ahead; ViNT's distance head widened; issue 14)")
    p.add_argument("--targets", default=None, choices=("executed", "expert"),
                   help="stage 1: what the proposal heads learn (executed: the recorded poses, the default; expert: the "
                        "privileged expert's poses from each frame along the drive's plan, the data's expert.npz; issue 14)")
    p.add_argument("--no-trajectory", action="store_true", help="ablation: without action prediction")
    p.add_argument("--no-world-model", action="store_true", help="ablation: without the world model")
    p.add_argument("--goal-offset-max", type=int, default=None,
                   help="stage 1: farthest training goal, frames ahead (default: the preset's, 64, covering the rollout episodes)")
    _add_common(p)
    a = p.parse_args(argv)
    _threads(a.threads)
    run = Path(a.out) / f"stage{a.stage}"
    if a.stage == 2:
        if a.head or a.baseline:
            raise SystemExit("navwm-train: --head / --baseline choose the stage-1 model; stage 2 continues the --init checkpoint as it is")
        init = Path(a.init) if a.init else Path(a.out) / "stage1" / "final"
        model = NavWM.from_pretrained(init)
        model.train()
        lineage = init_record(init)
    else:
        lineage = None
        try:
            over = stage1_overrides(a)
            if a.goal_offset_max is not None or a.goal_near_share:
                fr = preset(a.preset).frames
                over["frames"] = dataclasses.replace(fr, goal_offset_max=a.goal_offset_max if a.goal_offset_max is not None else fr.goal_offset_max,
                                                     goal_near_share=a.goal_near_share or 0.0)  # fmt: skip
        except ValueError as e:  # e.g. --head regression --num-anchors 4, --goal-offset-max 1
            raise SystemExit(f"navwm-train: {e}") from e
        vae = None
        if a.vae:
            from navwm.train.vae import load_vae

            vae = load_vae(a.vae)
            over["vae"] = vae.config
        try:
            cfg = preset(a.preset, **over)
        except ValueError as e:  # e.g. every module ablated at once
            raise SystemExit(f"navwm-train: {e}") from e
        torch.manual_seed(a.seed)  # identical initial weights on every rank
        model = NavWM(cfg)
        if vae is not None:
            model.vae.load_state_dict(vae.state_dict(), strict=True)
    source = build_source(a.data, model.config, "train", a.cache, a.seed, mixture=a.mixture)
    # Only the anchor head has a codebook; the baseline heads need no data-driven initialisation.
    if a.stage == 1 and model.trajectory is not None and model.trajectory.anchors is not None and not has_checkpoint(run):
        model.set_anchors(build_anchor_codebook(source.anchor_targets(), model.config.trajectory.num_anchors, seed=a.seed))
    tc = TrainConfig(run_dir=str(run), stage=a.stage, steps=a.steps, batch_size=a.batch, lr=a.lr, seed=a.seed, ckpt_every=a.ckpt_every, log_every=a.log_every, stop_after=a.stop_after, snapshot_at=tuple(a.snapshot_at), precision=a.precision, compile=a.compile)
    out = Trainer(model, source, tc, init=lineage).fit()
    if out is not None and int(os.environ.get("RANK", "0")) == 0:
        print(f"navwm-train: exported {out}")
    return 0


def init_record(init: Path) -> dict:
    """What a stage-2 run starts from: the checkpoint's path, step and git commit(s), from its
    normalization.json (older checkpoints without a record: "unknown")."""
    import json

    stats = init / STATS_NAME
    info = json.loads(stats.read_text()) if stats.is_file() else {}
    rec = {"path": str(init), "step": info.get("step"), "git_commit": info.get("git_commit", "unknown")}
    if info.get("git_commits"):
        rec["git_commits"] = info["git_commits"]
    return rec


def export_main(argv: list[str] | None = None) -> int:
    """navwm-export: copy a trained checkpoint (e.g. <run>/stage2/final) to a shippable folder."""
    import json
    import shutil

    p = argparse.ArgumentParser(prog="navwm-export", description="Write a NavWM checkpoint for shipping (optionally float16 weights).")
    p.add_argument("src", help="NavWM checkpoint folder")
    p.add_argument("dst", help="destination folder (e.g. checkpoints/navwm)")
    p.add_argument("--half", action="store_true", help="store weights in float16 (half the size)")
    p.add_argument("--metrics", nargs="*", default=[], help="metrics CSVs / loss plots to copy beside the weights")
    a = p.parse_args(argv)
    model = NavWM.from_pretrained(a.src)
    stats = Path(a.src) / STATS_NAME
    extra = json.loads(stats.read_text()) if stats.is_file() else {}
    extra = {k: v for k, v in extra.items() if k not in ("latent_scaling_factor", "metric_waypoint_spacing")}
    extra["exported_from"] = str(a.src)
    out = model.save_pretrained(a.dst, extra=extra, dtype=torch.float16 if a.half else None)
    for m in a.metrics:
        shutil.copy(m, out / Path(m).name)
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"navwm-export: {out} ({size / 2**20:.1f} MiB)")
    return 0


def main(argv: list[str] | None = None) -> int:
    return train_main(argv)


if __name__ == "__main__":
    sys.exit(main())
