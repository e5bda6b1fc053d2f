"""NavWM training objectives (paper sections 3.3-3.6).

    scale_invariant_log_loss   eq. 1, per frame over valid pixels, lambda = 0.5 by default
    semantic_loss              MSE on feature maps (paper) or cross-entropy on exact class ids
                               (benchmark scenes, which carry exact labels)
    anchor_loss / trajectory   eqs. 3-6: matched-anchor CE + Huber offsets, Huber on the matched
                               candidate's waypoints
    closest_candidate          the predicted candidate nearest the ground truth (ADE), which stage 2
                               conditions the CDiT on (paper 3.6)
    gmm_nll                    negative log-likelihood under a diagonal Gaussian mixture (the GMM
                               baseline head of Table 4)
    UncertaintyWeighting       eq. 8, Kendall et al.: sum_k 0.5 exp(-s_k) L_k + 0.5 s_k

Dimension letters: B batch, N horizon frames, K anchors / candidates, C classes, h, w map size,
F flattened trajectory features.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from navwm.constants import IGNORE_CLASS


def scale_invariant_log_loss(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None, lam: float = 0.5
) -> torch.Tensor:
    """Scale-invariant log-depth loss (Eigen et al., paper eq. 1), averaged over frames.

    For each frame with P valid pixels and g_p = log pred_p - log target_p:
        L_si = (1/P) sum g_p^2 - (lam/P^2) (sum g_p)^2
    pred, target: (..., h, w) positive metres (target <= 0 is treated as invalid);
    valid: optional (..., h, w) bool. Frames with no valid pixel contribute nothing; the result is
    the mean over frames that have at least one (0 when none has). With lam = 1 the loss is exactly
    invariant to a global scale of `pred`.
    """
    if pred.shape != target.shape:
        raise ValueError(f"depth pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    mask = target > 0
    if valid is not None:
        mask = mask & valid
    mask = mask.flatten(-2)  # (F..., P)
    g = torch.where(mask, torch.log(pred.clamp_min(1e-6)).flatten(-2) - torch.log(target.clamp_min(1e-6)).flatten(-2), 0.0)
    count = mask.sum(-1).to(pred.dtype)  # (F...,)
    has = count > 0
    p = count.clamp_min(1.0)
    per_frame = (g**2).sum(-1) / p - lam * g.sum(-1) ** 2 / p**2  # (F...,)
    if not bool(has.any()):
        return pred.sum() * 0.0
    return per_frame[has].mean()


def semantic_loss(pred: torch.Tensor, target: torch.Tensor, mode: str) -> torch.Tensor:
    """Semantic world-reasoning loss.

    mode "classes": pred (B, N, C, h, w) logits, target (B, N, h, w) int64 ids, IGNORE_CLASS skipped
    (cross-entropy, mean over labelled pixels). mode "features": pred and target (B, N, C, h, w)
    feature maps, MSE over the finite target entries (the paper's SAM-feature distillation; NaN
    marks a missing value). Samples without labels are left out by the caller (`has_semantic`).
    """
    if mode == "classes":
        b, n, c, h, w = pred.shape
        tgt = target.reshape(b * n, h, w)
        if not bool((tgt != IGNORE_CLASS).any()):
            return pred.sum() * 0.0
        return F.cross_entropy(pred.reshape(b * n, c, h, w), tgt, ignore_index=IGNORE_CLASS)
    if mode == "features":
        if pred.shape != target.shape:  # broadcasting would silently train on the wrong target
            raise ValueError(f"semantic features: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ "
                             "(is reasoning.semantic_channels the labels' channel count?)")  # fmt: skip
        ok = torch.isfinite(target)
        if not bool(ok.any()):
            return pred.sum() * 0.0
        return ((pred - torch.nan_to_num(target)) ** 2)[ok].mean()
    raise ValueError(f"semantic loss mode must be 'classes' or 'features', got {mode!r}")


def match_anchors(anchors: torch.Tensor, target_xy: torch.Tensor) -> torch.Tensor:
    """Index of the nearest anchor to each ground-truth target. anchors (K, 2), target (B, 2) -> (B,)."""
    return torch.cdist(target_xy, anchors).argmin(dim=-1)


def anchor_loss(
    intent_logits: torch.Tensor, offsets: torch.Tensor, anchors: torch.Tensor, target_xy: torch.Tensor, delta: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eqs. 3-4: L_anchor = -log pi_{k*} + Huber(dx_{k*}, dx_gt) + Huber(dy_{k*}, dy_gt).

    intent_logits (B, K), offsets (B, K, 2), anchors (K, 2), target_xy (B, 2) in spacing units.
    Returns (loss scalar, k* (B,)).
    """
    k_star = match_anchors(anchors, target_xy)  # (B,)
    ce = F.cross_entropy(intent_logits, k_star)
    gt_offset = target_xy - anchors[k_star]  # (B, 2)
    pred_offset = offsets[torch.arange(len(k_star)), k_star]  # (B, 2)
    huber = F.huber_loss(pred_offset, gt_offset, delta=delta, reduction="none").sum(-1).mean()
    return ce + huber, k_star


def trajectory_loss(
    pred_traj: torch.Tensor, gt_traj: torch.Tensor, k_star: torch.Tensor, delta: float = 1.0
) -> torch.Tensor:
    """Eq. 5: Huber loss on the matched candidate only. pred (B, K, N, D), gt (B, N, D), k* (B,)."""
    matched = pred_traj[torch.arange(len(k_star)), k_star]  # (B, N, D)
    return F.huber_loss(matched, gt_traj, delta=delta)


def closest_candidate(candidates: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Index (B,) of the candidate with the smallest ADE to the ground truth.

    candidates (B, K, N, 3), gt (B, N, 3) (x, y, yaw) in spacing units; ADE = mean over the N
    waypoints of the (x, y) Euclidean distance (yaw is ignored). Ties go to the lowest index.
    """
    if candidates.ndim != 4 or gt.ndim != 3 or candidates.shape[0] != gt.shape[0] or candidates.shape[2:] != gt.shape[1:]:
        raise ValueError(f"closest_candidate: candidates (B, K, N, 3) and gt (B, N, 3) expected, got {tuple(candidates.shape)}, {tuple(gt.shape)}")
    ade = (candidates[..., :2] - gt[:, None, :, :2]).norm(dim=-1).mean(-1)  # (B, K)
    return ade.argmin(-1)


def gmm_nll(logits: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample NLL (nats) of `target` under a diagonal Gaussian mixture.

    logits (B, K) mixture logits (weights w = softmax), mean and log_std (B, K, F), target (B, F):
        NLL = -log sum_k w_k prod_f N(target_f; mean_kf, exp(log_std_kf)^2)
            = -logsumexp_k [log w_k - sum_f (0.5 z_kf^2 + log_std_kf + 0.5 log 2 pi)],
        z_kf = (target_f - mean_kf) / exp(log_std_kf).
    Returns (B,). Clamping the std is the caller's job (it bounds the NLL from below).
    """
    if mean.shape != log_std.shape or mean.shape[:2] != logits.shape or target.shape != (mean.shape[0], mean.shape[2]):
        raise ValueError(f"gmm_nll: logits (B, K), mean/log_std (B, K, F), target (B, F) expected, got "
                         f"{tuple(logits.shape)}, {tuple(mean.shape)}, {tuple(log_std.shape)}, {tuple(target.shape)}")
    z = (target[:, None] - mean) * torch.exp(-log_std)  # (B, K, F)
    log_comp = -(0.5 * z**2 + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)  # (B, K)
    return -torch.logsumexp(log_comp + logits.log_softmax(-1), dim=-1)  # (B,)


class UncertaintyWeighting(nn.Module):
    """Eq. 8 (Kendall et al. 2018): L = sum_k 0.5 * exp(-s_k) * L_k + 0.5 * s_k, s_k learned log-variances."""

    def __init__(self, tasks: tuple[str, ...]):
        super().__init__()
        if len(set(tasks)) != len(tasks) or not tasks:
            raise ValueError(f"uncertainty weighting needs distinct task names, got {tasks}")
        self.tasks = tuple(tasks)
        self.log_vars = nn.Parameter(torch.zeros(len(tasks)))

    def forward(self, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        total = self.log_vars.sum() * 0.0
        for i, name in enumerate(self.tasks):
            if name in losses:
                s = self.log_vars[i]
                total = total + 0.5 * torch.exp(-s) * losses[name] + 0.5 * s
        return total

    def as_dict(self) -> dict[str, float]:
        return {f"log_var/{t}": float(v) for t, v in zip(self.tasks, self.log_vars.detach())}
