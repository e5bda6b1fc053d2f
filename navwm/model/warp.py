"""The paper's dense flow field, made from geometry: depth-based forward warping (issue 13).

The paper turns each action into a dense optical-flow field of the camera motion. Here the field is
computed from the depth of the current frame (recorded in stage 1, predicted by world reasoning in
stage 2 and at inference) and the candidate's future pose:

    pixel (u, v) of the current frame  --depth z-->  X = z K^-1 (u, v, 1)   (current camera)
    X_tgt = R^T (X - t)                                                      (candidate camera)
    (u', v') = K X_tgt / X_tgt.z                                             (candidate image)

with (R, t) from `navwm.model.rays.relative_pose_to_camera`. A pixel whose depth is +inf (sky, or
nothing within the renderer's range) sits at infinity: X_tgt = R^T K^-1 (u, v, 1), so it moves by the
rotation alone. `forward_warp` splats every current pixel to where it lands, with a z-buffer so the
nearest surface wins, and returns for each TARGET pixel:

    warped   (B, C, H, W)  the current frame (or any pixel-aligned map: latents, labels) seen from the
                           candidate pose; 0 where nothing landed
    visible  (B, 1, H, W)  1 where some current pixel landed, 0 in disocclusions and at pixels that
                           came from outside the current view (the holes the CDiT must fill)
    flow     (B, 2, H, W)  backward flow in pixels: (u_src - u, v_src - v), where the target pixel's
                           content sits in the current frame; pixel-aligned with the target (so with
                           z_tau), 0 in holes
    depth    (B, 1, H, W)  z-depth at the target pose (inf for sky, 0 in holes)

Choices, and why:
* Forward splatting, not backward sampling: the current frame's depth is what world reasoning gives
  for the observation, and the holes it leaves ARE the disocclusion mask the issue asks for
  (backward warping with the current depth would need the target depth, and smears disocclusions).
* Super-sampling (`supersample` = 2): every current pixel is split into s x s sub-pixels (with the
  pixel's value, and nearest-resized depth so no "flying" depth between a foreground edge and the background) before
  splatting; driving forward magnifies the centre of the view, and with one splat per pixel it would
  crack into a grid of holes.
* Soft z-buffer: splats within `z_tolerance` (relative) of the nearest depth in a target pixel are
  averaged, the rest are occluded. Averaging the few splats of one surface anti-aliases the result.
* Invalid depth (NaN, 0, negative, -inf) is a documented mask, not an error: such pixels are not
  splatted, so they only ever produce holes, never NaN. Points that land behind the candidate camera
  (closer than `near` metres) are dropped the same way.
* `fill_holes` is a pull-push (image pyramid) fill, fully batched: the no-learning baseline and the
  pixel-space prior fill the holes so that the VAE encoder sees a plausible image; the CDiT still gets
  the mask and learns what belongs in them.

Shapes: B batch, C channels, H x W image, s supersampling factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from navwm.model.rays import _check_rel_pose, as_intrinsics, relative_pose_to_camera

# z-buffer key of points at infinity: any finite surface is nearer.
_FAR_KEY = 1.0e8


@dataclass
class Warp:
    """`forward_warp`'s output; see the module docstring for each field."""

    warped: torch.Tensor  # (B, C, H, W)
    visible: torch.Tensor  # (B, 1, H, W) float {0, 1}
    flow: torch.Tensor  # (B, 2, H, W) pixels, backward (target -> current)
    depth: torch.Tensor  # (B, 1, H, W) metres at the target pose; inf = sky, 0 = hole


def check_depth(depth: torch.Tensor, b: int, h: int, w: int) -> torch.Tensor:
    if not isinstance(depth, torch.Tensor) or depth.shape != (b, h, w) or not depth.is_floating_point():
        shape = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ValueError(f"warp: depth must be a float ({b}, {h}, {w}) tensor of metres (inf = sky), got {shape}")
    return depth


def depth_with_sky(depth: torch.Tensor, sky: torch.Tensor | None = None, no_hit_is_sky: bool = False) -> torch.Tensor:
    """Mark pixels at infinity: +inf where `sky` (bool, same shape) is True, and, with
    `no_hit_is_sky`, where depth is 0 (the benchmark's PNG code for "no hit / beyond range").
    Other invalid values (NaN, negatives) are left as they are: `forward_warp` masks them."""
    out = depth.clone()
    if no_hit_is_sky:
        out = torch.where(out == 0, torch.full_like(out, math.inf), out)
    if sky is not None:
        if sky.shape != depth.shape:
            raise ValueError(f"warp: sky mask {tuple(sky.shape)} must match depth {tuple(depth.shape)}")
        out = torch.where(sky, torch.full_like(out, math.inf), out)
    return out


def source_points(depth: torch.Tensor, intrinsics: Any, supersample: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Back-project every (sub-)pixel of the current frame.

    depth (B, h, w) z-depth metres at any resolution (resized by nearest to the image grid times
    `supersample`). Returns (points (B, P, 3) current camera; finite ones are X = z * ray, the
    ones at infinity are the ray direction itself, `finite` (B, P) bool, `valid` (B, P) bool),
    P = (H s)(W s), row-major over the sub-pixel grid of the image size in `intrinsics`.
    """
    k = as_intrinsics(intrinsics)
    hs, ws = int(round(k.height)) * supersample, int(round(k.width)) * supersample
    d = depth if depth.shape[-2:] == (hs, ws) else F.interpolate(depth[:, None], size=(hs, ws), mode="nearest")[:, 0]  # (B, Hs, Ws)
    dev, dt = depth.device, torch.float32
    u = (torch.arange(ws, device=dev, dtype=dt) + 0.5) / supersample  # (Ws,) continuous pixel x
    v = (torch.arange(hs, device=dev, dtype=dt) + 0.5) / supersample  # (Hs,)
    vv, uu = torch.meshgrid(v, u, indexing="ij")  # (Hs, Ws)
    ray = torch.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, torch.ones_like(uu)], -1).reshape(1, -1, 3)  # (1, P, 3)
    z = d.reshape(d.shape[0], -1).float()  # (B, P)
    finite = torch.isfinite(z) & (z > 0)
    at_inf = torch.isposinf(z)
    zc = torch.where(finite, z, torch.ones_like(z))  # (B, P) no inf * 0 anywhere
    pts = torch.where(finite[..., None], ray * zc[..., None], ray.expand(z.shape[0], -1, -1))  # (B, P, 3)
    return pts, finite, finite | at_inf


def forward_warp(
    src: torch.Tensor,
    depth: torch.Tensor,
    rel_pose: torch.Tensor,
    intrinsics: Any,
    supersample: int = 2,
    z_tolerance: float = 0.03,
    near: float = 0.05,
    values: bool = True,
) -> Warp:
    """Warp `src` (B, C, H, W) (the current frame, or any map aligned with it) to the camera at
    `rel_pose` (B, 3) = (dx, dy, dyaw) metres / radians in the current robot frame, using the
    current frame's z-depth `depth` (B, h, w) metres (+inf at infinity; NaN / <= 0 are not
    splatted). `intrinsics` are those of the (H, W) image. See the module docstring. With
    `values=False` only the z-buffer (`depth`, `visible`) is computed; `warped` and `flow` are zeros."""
    _check_rel_pose(rel_pose)
    if src.ndim != 4:
        raise ValueError(f"warp: src must be (B, C, H, W), got {tuple(src.shape)}")
    b, c, h, w = src.shape
    if rel_pose.shape[0] != b:
        raise ValueError(f"warp: {rel_pose.shape[0]} poses for {b} images")
    if not bool(torch.isfinite(rel_pose).all()):
        raise ValueError(f"warp: rel_pose must be finite, got {rel_pose.tolist()}")
    if depth.ndim != 3 or depth.shape[0] != b or not depth.is_floating_point():
        raise ValueError(f"warp: depth must be a float (B={b}, h, w) tensor of metres, got {tuple(depth.shape)}")
    if not isinstance(supersample, int) or supersample < 1:
        raise ValueError(f"warp: supersample must be a positive int, got {supersample!r}")
    k = as_intrinsics(intrinsics)
    if (int(round(k.height)), int(round(k.width))) != (h, w):
        raise ValueError(f"warp: intrinsics are for {k.width:g}x{k.height:g} images, src is {w}x{h}")
    s = supersample
    pts, finite, valid = source_points(depth, k, s)  # (B, P, 3), (B, P), (B, P)
    rot, t = relative_pose_to_camera(rel_pose.float())  # (B, 3, 3), (B, 3)
    # X_tgt = R^T (X - t) for finite points, R^T d for points at infinity (translation has no effect).
    shifted = pts - torch.where(finite[..., None], t[:, None, :], torch.zeros_like(pts))  # (B, P, 3)
    x_tgt = torch.einsum("bji,bpj->bpi", rot, shifted)  # (B, P, 3) = (R^T shifted) per point
    zt = x_tgt[..., 2]  # (B, P)
    in_front = torch.where(finite, zt > near, zt > 1e-6)
    zsafe = torch.where(in_front, zt, torch.ones_like(zt))
    u_t = k.fx * x_tgt[..., 0] / zsafe + k.cx  # (B, P) continuous target pixel x
    v_t = k.fy * x_tgt[..., 1] / zsafe + k.cy
    col, row = torch.floor(u_t), torch.floor(v_t)
    ok = valid & in_front & (col >= 0) & (col < w) & (row >= 0) & (row < h) & torch.isfinite(u_t) & torch.isfinite(v_t)
    key_z = torch.where(finite, zt, torch.full_like(zt, _FAR_KEY))  # (B, P)
    pix = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).long() + torch.arange(b, device=src.device)[:, None] * (h * w)  # (B, P)
    pix, key_z = pix.reshape(-1), key_z.reshape(-1)
    sel = torch.nonzero(ok.reshape(-1)).squeeze(1)  # (P_ok,) one nonzero, then plain gathers (measured faster than masks)
    pix_ok = pix[sel]
    z_ok = key_z[sel]
    n = b * h * w
    zmin = torch.full((n,), math.inf, device=src.device)
    zmin = zmin.scatter_reduce(0, pix_ok, z_ok, reduce="amin", include_self=True)  # (B*H*W,)
    win = torch.nonzero(z_ok <= zmin[pix_ok] * (1.0 + z_tolerance)).squeeze(1)  # the nearest surface of each target pixel
    sel_w = sel[win]  # (P_w,) indices into the B*P sub-pixels
    pix_w = pix_ok[win]
    cnt = torch.zeros(n, device=src.device).index_add_(0, pix_w, torch.ones(len(pix_w), device=src.device))  # (B*H*W,)
    visible = (cnt > 0).float().reshape(b, 1, h, w)
    if values:
        # Values of the source sub-pixels: each takes its pixel's value (nearest), so a zero motion is the identity.
        src_s = src if s == 1 else src.repeat_interleave(s, 2).repeat_interleave(s, 3)  # (B, C, Hs, Ws)
        vals = src_s.permute(0, 2, 3, 1).reshape(-1, c)[sel_w]  # (P_w, C)
        # Backward flow of each splat: where it came from minus the centre of the pixel it landed in.
        us = ((torch.arange(w * s, device=src.device, dtype=torch.float32) + 0.5) / s)  # (Ws,)
        vs = ((torch.arange(h * s, device=src.device, dtype=torch.float32) + 0.5) / s)  # (Hs,)
        vv, uu = torch.meshgrid(vs, us, indexing="ij")
        uv_src = torch.stack([uu, vv], -1).reshape(-1, 2)[sel_w % (h * w * s * s)]  # (P_w, 2)
        cr = torch.stack([col.reshape(-1)[sel_w], row.reshape(-1)[sel_w]], -1) + 0.5  # (P_w, 2) target pixel centres
        acc = torch.zeros(n, c, device=src.device, dtype=vals.dtype).index_add_(0, pix_w, vals)
        facc = torch.zeros(n, 2, device=src.device).index_add_(0, pix_w, uv_src - cr)
        denom = cnt.clamp_min(1.0)[:, None]
        warped = (acc / denom.to(acc.dtype)).reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous()  # (B, C, H, W)
        flow = (facc / denom).reshape(b, h, w, 2).permute(0, 3, 1, 2).contiguous()  # (B, 2, H, W)
    else:  # only the z-buffer is wanted (warp_image splats depth, then samples colours backwards)
        warped = src.new_zeros(b, c, h, w)
        flow = torch.zeros(b, 2, h, w, device=src.device)
    dz = torch.where(zmin >= _FAR_KEY, torch.full_like(zmin, math.inf), zmin)
    dz = torch.where(torch.isinf(zmin), torch.zeros_like(zmin), dz).reshape(b, 1, h, w)
    return Warp(warped=warped.to(src.dtype), visible=visible, flow=flow, depth=dz)



def forward_warp_poses(src: torch.Tensor, depth: torch.Tensor, rel_pose: torch.Tensor, intrinsics: Any, z_tolerance: float = 0.03,
                       near: float = 0.05, chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """One frame `src` (1, C, H, W) with its z-depth `depth` (1, H, W) warped to many cameras `rel_pose` (P, 3):
    (warped (P, C, H, W), visible (P, 1, H, W)), the `warped` and `visible` of `forward_warp` with `supersample=1`
    for each pose (the same z-buffer and tolerance, no flow). The goal verifier's hypotheses share one source,
    so the points are back-projected once and the poses go through in chunks that stay in cache."""
    _check_rel_pose(rel_pose)
    if src.ndim != 4 or src.shape[0] != 1 or depth.ndim != 3 or depth.shape[0] != 1 or not depth.is_floating_point():
        raise ValueError(f"forward_warp_poses: need src (1, C, H, W) and a float depth (1, h, w), got {tuple(src.shape)}, {tuple(depth.shape)}")
    if not bool(torch.isfinite(rel_pose).all()):
        raise ValueError(f"forward_warp_poses: rel_pose must be finite, got {rel_pose.tolist()}")
    _, c, h, w = src.shape
    k = as_intrinsics(intrinsics)
    if (int(round(k.height)), int(round(k.width))) != (h, w):
        raise ValueError(f"forward_warp_poses: intrinsics are for {k.width:g}x{k.height:g} images, src is {w}x{h}")
    pts, finite, valid = source_points(depth, k, 1)  # (1, N, 3), (1, N), (1, N)
    keep = torch.nonzero(valid[0]).squeeze(1)  # (Nv,) only points that can land
    pts, fin = pts[0, keep], finite[0, keep]  # (Nv, 3), (Nv,)
    vals = src[0].permute(1, 2, 0).reshape(-1, c)[keep].float()  # (Nv, C)
    key_far = torch.full_like(pts[:, 2], _FAR_KEY)
    warped, visible = [], []
    n = h * w
    for rp in torch.split(rel_pose.float(), chunk):
        b = len(rp)
        rot, t = relative_pose_to_camera(rp)  # (b, 3, 3), (b, 3)
        shifted = pts[None] - torch.where(fin[None, :, None], t[:, None, :], torch.zeros(1, 1, 3))  # (b, Nv, 3)
        x_tgt = torch.einsum("bji,bpj->bpi", rot, shifted)
        zt = x_tgt[..., 2]
        in_front = torch.where(fin[None], zt > near, zt > 1e-6)
        zsafe = torch.where(in_front, zt, torch.ones_like(zt))
        u_t = k.fx * x_tgt[..., 0] / zsafe + k.cx
        v_t = k.fy * x_tgt[..., 1] / zsafe + k.cy
        col, row = torch.floor(u_t), torch.floor(v_t)
        ok = in_front & (col >= 0) & (col < w) & (row >= 0) & (row < h) & torch.isfinite(u_t) & torch.isfinite(v_t)
        key_z = torch.where(fin[None], zt, key_far[None])
        pix = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).long() + torch.arange(b)[:, None] * n  # (b, Nv)
        sel = torch.nonzero(ok.reshape(-1)).squeeze(1)
        pix_ok, z_ok = pix.reshape(-1)[sel], key_z.reshape(-1)[sel]
        zmin = torch.full((b * n,), math.inf).scatter_reduce(0, pix_ok, z_ok, reduce="amin", include_self=True)
        win = torch.nonzero(z_ok <= zmin[pix_ok] * (1.0 + z_tolerance)).squeeze(1)
        pix_w = pix_ok[win]
        cnt = torch.zeros(b * n).index_add_(0, pix_w, torch.ones(len(pix_w)))
        acc = torch.zeros(b * n, c).index_add_(0, pix_w, vals[sel[win] % len(keep)])
        warped.append((acc / cnt.clamp_min(1.0)[:, None]).reshape(b, h, w, c).permute(0, 3, 1, 2))
        visible.append((cnt > 0).float().reshape(b, 1, h, w))
    return torch.cat(warped).to(src.dtype), torch.cat(visible)

def fill_holes(img: torch.Tensor, visible: torch.Tensor, min_size: int = 1) -> torch.Tensor:
    """Pull-push hole filling: img (B, C, H, W), visible (B, 1, H, W) in [0, 1] -> (B, C, H, W).

    Pull: halve the resolution with visibility-weighted averages down to `min_size`. Push: from
    coarse to fine, holes take the bilinearly up-sampled coarser level; visible pixels keep their
    value. The pyramid always has the same depth, so a frame's fill never depends on the other
    frames of the batch (DDP ranks and single processes agree). A frame with nothing visible comes
    back as zeros (nothing to fill from)."""
    if img.ndim != 4 or visible.shape != (img.shape[0], 1, *img.shape[2:]):
        raise ValueError(f"warp: fill_holes needs img (B, C, H, W) and visible (B, 1, H, W), got {tuple(img.shape)}, {tuple(visible.shape)}")
    levels = [(img * visible, visible)]
    while min(levels[-1][1].shape[-2:]) > max(1, min_size):
        acc, wgt = levels[-1]
        levels.append((F.avg_pool2d(acc, 2, ceil_mode=True), F.avg_pool2d(wgt, 2, ceil_mode=True)))
    acc, wgt = levels[-1]
    out = acc / wgt.clamp_min(1e-6)  # (B, C, h', w') normalised coarsest level
    for acc, wgt in reversed(levels[:-1]):
        up = F.interpolate(out, size=acc.shape[-2:], mode="bilinear", align_corners=False)
        norm = acc / wgt.clamp_min(1e-6)
        a = wgt.clamp(0.0, 1.0)
        out = a * norm + (1.0 - a) * up
    return out


def close_depth_cracks(depth: torch.Tensor, radius: int = 2) -> torch.Tensor:
    """Fill the cracks a forward splat leaves where the view magnifies (driving towards a surface):
    depth (B, 1, H, W) with 0 = hole, inf = sky. Holes take the nearest (smallest) depth of their
    (2 radius + 1)² neighbourhood, once; holes wider than that stay holes (disocclusions). Taking the
    nearest lets a foreground edge grow by up to `radius` pixels into a disocclusion, which the
    occlusion test of `backward_sample` then rejects where the current frame disagrees."""
    big = torch.where(depth > 0, depth, torch.full_like(depth, math.inf))  # holes never win the min
    big = torch.where(torch.isinf(depth), torch.full_like(depth, _FAR_KEY), big)  # sky competes as "far"
    k = 2 * radius + 1
    near = -F.max_pool2d(-big, k, stride=1, padding=radius)
    near = torch.where(near >= _FAR_KEY, torch.where(torch.isinf(near), torch.zeros_like(near), torch.full_like(near, math.inf)), near)
    return torch.where(depth > 0, depth, near)


LANCZOS_A = 3  # lobes of the Lanczos kernel (6 x 6 taps)


def _lanczos_weights(d: torch.Tensor, a: int) -> torch.Tensor:
    return torch.where(d < a, torch.sinc(d) * torch.sinc(d / a), torch.zeros_like(d))


CUBIC_A = -0.75  # Keys' cubic convolution parameter, the one torch's bicubic grid_sample uses


def _cubic_weights(d: torch.Tensor) -> torch.Tensor:
    a = CUBIC_A
    near = ((a + 2) * d - (a + 3)) * d * d + 1
    far = ((a * d - 5 * a) * d + 8 * a) * d - 4 * a
    return torch.where(d <= 1, near, torch.where(d < 2, far, torch.zeros_like(d)))


def kernel_sample(src: torch.Tensor, us: torch.Tensor, vs: torch.Tensor, kernel: str = "lanczos", a: int = LANCZOS_A,
                  tap_depth: torch.Tensor | None = None, point_depth: torch.Tensor | None = None,
                  tolerance: float = 0.1, min_weight: float = 0.3) -> torch.Tensor:
    """Separable resampling of `src` (B, C, H, W) at pixel positions (us, vs) (B, h, w) (pixel centres
    at i + 0.5, as `backward_sample` computes them), border-clamped: `kernel` "lanczos" (Lanczos-`a`,
    2a x 2a taps, weights normalised per axis) or "cubic" (Keys, A = -0.75, 4 x 4 taps: torch's bicubic).

    Depth-aware taps (`tap_depth` (B, H, W) metres of `src`'s pixels, inf = sky, and `point_depth`
    (B, h, w) the sampled point's own depth in `src`'s camera, inf = sky): a tap counts only where its
    depth agrees with the point's within `tolerance` (relative; sky with sky), and the weights are
    renormalised over the taps that do. So a point on a tree trunk is not blended with the wall behind
    it across the silhouette (a joint-bilateral resampling). Where the agreeing taps carry less than
    `min_weight` of the kernel, the plain weights are kept."""
    b, c, hs, ws = src.shape
    x, y = us - 0.5, vs - 0.5  # continuous index coordinates
    x0, y0 = torch.floor(x), torch.floor(y)
    if kernel == "lanczos":
        offs = torch.arange(-a + 1, a + 1, device=src.device, dtype=src.dtype)  # (2a,)
        fn = lambda d: _lanczos_weights(d, a)  # noqa: E731
    elif kernel == "cubic":
        offs = torch.arange(-1, 3, device=src.device, dtype=src.dtype)  # (4,)
        fn = _cubic_weights
    else:
        raise ValueError(f"warp: kernel must be 'lanczos' or 'cubic', got {kernel!r}")

    def taps(p, p0, size):
        idx = p0[..., None] + offs  # (B, h, w, n)
        wgt = fn((p[..., None] - idx).abs())
        wgt = wgt / wgt.sum(-1, keepdim=True).clamp_min(1e-8)
        return idx.clamp(0, size - 1).long(), wgt

    ix, wx = taps(x, x0, ws)
    iy, wy = taps(y, y0, hs)
    n = len(offs)
    flat = src.reshape(b, c, hs * ws)
    lin = (iy[..., :, None] * ws + ix[..., None, :]).reshape(b, -1)  # (B, h*w*n*n)
    vals = torch.gather(flat, 2, lin[:, None, :].expand(b, c, -1)).reshape(b, c, *us.shape[1:], n, n)
    wgt = wy[..., :, None] * wx[..., None, :]  # (B, h, w, n, n)
    if tap_depth is not None:
        if point_depth is None or tap_depth.shape != (b, hs, ws) or point_depth.shape != us.shape:
            raise ValueError(f"warp: depth-aware sampling needs tap_depth {(b, hs, ws)} and point_depth {tuple(us.shape)}")
        q, gx, gy = inverse_depth_planes(tap_depth)  # (B, H, W) each
        qt, gxt, gyt = (torch.gather(m.reshape(b, hs * ws), 1, lin).reshape(wgt.shape) for m in (q, gx, gy))
        bad = torch.gather((~(torch.isfinite(tap_depth) | torch.isposinf(tap_depth)) | (tap_depth <= 0)).reshape(b, hs * ws), 1, lin).reshape(wgt.shape)
        # The tap's surface, continued to the sampled point along its own inverse-depth plane.
        dx = x[..., None, None] - ix[..., None, :].to(x.dtype)  # (B, h, w, 1, n)
        dy = y[..., None, None] - iy[..., :, None].to(y.dtype)  # (B, h, w, n, 1)
        q_at = qt + gxt * dx + gyt * dy
        pd = point_depth.float()[..., None, None]
        q_p = torch.where(torch.isfinite(pd) & (pd > 0), 1.0 / pd.clamp_min(1e-6), torch.zeros_like(pd))  # sky: 0
        agree = ~bad & ((q_at - q_p).abs() <= tolerance * torch.maximum(q_p, qt))
        agree = agree | (~bad & (q_p == 0) & (qt == 0))  # sky with sky
        masked = wgt * agree
        tot = masked.sum((-1, -2), keepdim=True)
        use = tot >= min_weight
        wgt = torch.where(use, masked / torch.where(use, tot, torch.ones_like(tot)), wgt)
    return (vals * wgt[:, None]).sum((-1, -2))


GUIDE_SIGMA = 0.1  # colour range (frame in [0, 1]) of the guided depth up-sampling


def guided_upsample_depth(depth: torch.Tensor, image: torch.Tensor, sigma_color: float = GUIDE_SIGMA,
                          sigma_space: float = 0.6) -> torch.Tensor:
    """Joint bilateral up-sampling of a coarse depth map (B, r, r) metres (+inf = sky; NaN / <= 0 =
    invalid) to the frame's (H, W), guided by the frame (B, 3, H, W) in [0, 1]: each pixel averages the
    inverse depth of the 3 x 3 coarse cells around it, weighted by distance (Gaussian, `sigma_space`
    coarse cells) and by how close each cell's mean colour is to the pixel's own (Gaussian,
    `sigma_color`). So a silhouette in the depth moves onto the colour edge the frame shows, where
    nearest or bilinear up-sampling puts it anywhere within a coarse cell. A pixel is sky where sky
    cells carry most of its weight, invalid (NaN) where no valid cell is near. World reasoning's
    depth is 32 x 32 for a 64 x 64 frame."""
    b, r, rw = depth.shape
    h, w = image.shape[-2:]
    if h % r or w % rw or h // r != w // rw:
        raise ValueError(f"warp: guided up-sampling needs a frame {w}x{h} that is a whole multiple of the depth {rw}x{r}")
    f = h // r
    z = depth.float()
    finite = torch.isfinite(z) & (z > 0)
    sky = torch.isposinf(z)
    q = inverse_depth(z)
    guide = F.avg_pool2d(image.float(), f)  # (B, 3, r, r) each cell's mean colour

    def nb(x: torch.Tensor) -> torch.Tensor:  # (B, C, r, r) -> (B, C, 9, H, W): the 3 x 3 cells around each pixel's cell
        c = x.shape[1]
        u = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3).reshape(b, c, 9, r, rw)
        return u.repeat_interleave(f, 3).repeat_interleave(f, 4)

    qn, fn, sn = nb(q[:, None])[:, 0], nb(finite.float()[:, None])[:, 0], nb(sky.float()[:, None])[:, 0]  # (B, 9, H, W)
    gn = nb(guide)  # (B, 3, 9, H, W)
    # distance (coarse cells) from each pixel's centre to the 9 cell centres
    pos = (torch.arange(h, device=z.device, dtype=torch.float32) + 0.5) / f  # (H,) coarse coordinates
    cell = torch.floor(pos)
    off = torch.tensor([-1.0, 0.0, 1.0], device=z.device)
    dy = (cell[None, :] + off[:, None] + 0.5) - pos[None, :]  # (3, H)
    posx = (torch.arange(w, device=z.device, dtype=torch.float32) + 0.5) / f
    dx = (torch.floor(posx)[None, :] + off[:, None] + 0.5) - posx[None, :]  # (3, W)
    d2 = dy[:, None, :, None] ** 2 + dx[None, :, None, :] ** 2  # (3, 3, H, W)
    ws = torch.exp(-d2.reshape(9, h, w) / (2 * sigma_space**2))[None]  # (1, 9, H, W)
    wc = torch.exp(-((gn - image.float()[:, :, None]) ** 2).sum(1) / (2 * sigma_color**2))  # (B, 9, H, W)
    wt = ws * wc
    w_fin, w_sky = (wt * fn).sum(1), (wt * sn).sum(1)
    q_up = (wt * fn * qn).sum(1) / w_fin.clamp_min(1e-12)
    out = torch.where(w_fin > 0, 1.0 / q_up.clamp_min(1e-12), torch.full_like(q_up, math.nan))
    out = torch.where(w_sky > w_fin, torch.full_like(out, math.inf), out)
    return out


def inverse_depth(depth: torch.Tensor) -> torch.Tensor:
    """1 / depth where finite and > 0, else 0 (the sky, +inf, and invalid values alike), float32."""
    d = depth.float()
    return torch.where(torch.isfinite(d) & (d > 0), 1.0 / d.clamp_min(1e-6), torch.zeros_like(d))


def inverse_depth_planes(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse depth q = 1 / z of a (B, H, W) depth map (sky / +inf -> 0, invalid -> 0) and its
    slope-limited gradients per pixel (minmod of the forward and backward differences, so a
    silhouette's jump never enters the slope of the surfaces on either side). A plane's inverse
    depth is affine in the image coordinates, so q + g . d continues a tap's surface exactly on
    floors and walls seen at grazing angles, where depth itself changes by 10-30 % a row."""
    q = inverse_depth(depth)

    def minmod(a: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return torch.where(a * c > 0, torch.where(a.abs() < c.abs(), a, c), torch.zeros_like(a))

    qp = F.pad(q[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    gx = minmod(qp[:, 1:-1, 2:] - q, q - qp[:, 1:-1, :-2])
    gy = minmod(qp[:, 2:, 1:-1] - q, q - qp[:, :-2, 1:-1])
    return q, gx, gy


def lanczos_sample(src: torch.Tensor, us: torch.Tensor, vs: torch.Tensor, a: int = LANCZOS_A) -> torch.Tensor:
    """Separable Lanczos-`a` resampling (`kernel_sample` with kernel "lanczos"). Keeps more of a frame's
    fine texture than bicubic at fractional shifts (issue 13's sharpness); overshoots like it (callers clamp)."""
    return kernel_sample(src, us, vs, "lanczos", a)


def backward_sample(src: torch.Tensor, src_depth: torch.Tensor, tgt_depth: torch.Tensor, rel_pose: torch.Tensor, intrinsics: Any,
                    occlusion_tolerance: float = 0.1, mode: str = "bilinear", depth_tolerance: float = 0.1) -> Warp:
    """Backward warp: each target pixel with a depth (tgt_depth (B, 1, H, W): 0 = unknown, inf = sky) is
    back-projected in the target camera, moved into the current camera and bilinearly sampled from
    `src` (B, C, H, W). Visible where it lands inside the current view, in front of it, and (finite
    depth) where the current frame's own depth `src_depth` (B, h, w), sampled there, agrees within
    `occlusion_tolerance` (relative): otherwise something nearer covered that point at time t."""
    b, c, h, w = src.shape
    k = as_intrinsics(intrinsics)
    rot, t = relative_pose_to_camera(rel_pose.float())  # X_cur = R X_tgt + t
    dev = src.device
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32) + 0.5, torch.arange(w, device=dev, dtype=torch.float32) + 0.5, indexing="ij")
    ray = torch.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, torch.ones_like(u)], -1).reshape(1, -1, 3)  # (1, HW, 3)
    z = tgt_depth.reshape(b, -1)  # (B, HW)
    finite = torch.isfinite(z) & (z > 0)
    sky = torch.isposinf(z)
    zc = torch.where(finite, z, torch.ones_like(z))
    x_tgt = ray * zc[..., None]  # (B, HW, 3) (the ray itself for the sky)
    x_cur = torch.einsum("bij,bpj->bpi", rot, x_tgt) + torch.where(finite[..., None], t[:, None, :], torch.zeros_like(x_tgt))
    zcur = x_cur[..., 2]
    front = torch.where(finite, zcur > 1e-3, zcur > 1e-6)
    zs = torch.where(front, zcur, torch.ones_like(zcur))
    us = k.fx * x_cur[..., 0] / zs + k.cx  # (B, HW) pixels in the current frame
    vs = k.fy * x_cur[..., 1] / zs + k.cy
    inside = (us >= 0) & (us <= w) & (vs >= 0) & (vs <= h)
    grid = torch.stack([us / w * 2 - 1, vs / h * 2 - 1], -1).reshape(b, h, w, 2)  # align_corners=False convention
    grid = torch.where(torch.isfinite(grid), grid, torch.zeros_like(grid))
    if mode == "lanczos":
        out = lanczos_sample(src.float(), us.reshape(b, h, w), vs.reshape(b, h, w))
    elif mode in ("bicubic_depth", "lanczos_depth"):
        hs_, ws_ = src.shape[-2:]
        sd_full = src_depth.float()
        if sd_full.shape[-2:] != (hs_, ws_):  # a coarser depth map (world reasoning's): bilinear in inverse depth
            ok_d = torch.isposinf(sd_full) | (torch.isfinite(sd_full) & (sd_full > 0))
            q_up = F.interpolate(inverse_depth(sd_full)[:, None], size=(hs_, ws_), mode="bilinear", align_corners=False)[:, 0]
            bad_up = F.interpolate((~ok_d).float()[:, None], size=(hs_, ws_), mode="nearest")[:, 0] > 0
            sd_full = torch.where(bad_up, torch.full_like(q_up, math.nan), torch.where(q_up > 0, 1.0 / q_up.clamp_min(1e-12), torch.full_like(q_up, math.inf)))
        pdepth = torch.where(finite, zcur, torch.where(sky, torch.full_like(zcur, math.inf), torch.zeros_like(zcur)))
        out = kernel_sample(src.float(), us.reshape(b, h, w), vs.reshape(b, h, w), "cubic" if mode == "bicubic_depth" else "lanczos",
                            tap_depth=sd_full, point_depth=pdepth.reshape(b, h, w), tolerance=depth_tolerance)
    else:
        out = F.grid_sample(src.float(), grid, mode=mode, padding_mode="border", align_corners=False)  # (B, C, H, W)
    ok = (finite | sky) & front & inside
    # Occlusion test against the current frame's depth: the point was hidden at time t if even the
    # farthest depth of the current frame's 3 x 3 neighbourhood where it lands is nearer than it (a
    # plain nearest sample would reject rows of a floor seen at a grazing angle, where depth changes
    # by more than the tolerance from one pixel row to the next).
    sd = src_depth[:, None].float()
    sd_big = torch.where(torch.isfinite(sd) & (sd > 0), sd, torch.where(torch.isposinf(sd), torch.full_like(sd, _FAR_KEY), torch.zeros_like(sd)))
    far = F.max_pool2d(sd_big, 3, stride=1, padding=1)
    z_src = F.grid_sample(far, grid, mode="nearest", padding_mode="border", align_corners=False).reshape(b, -1)
    agree = torch.where(finite, z_src >= (1.0 - occlusion_tolerance) * zcur, z_src >= _FAR_KEY * 0.5)
    ok = ok & agree
    visible = ok.float().reshape(b, 1, h, w)
    flow = torch.stack([us - u.reshape(1, -1), vs - v.reshape(1, -1)], 1).reshape(b, 2, h, w) * visible
    warped = out * visible
    depth = torch.where(ok, torch.where(sky, torch.full_like(z, math.inf), z), torch.zeros_like(z)).reshape(b, 1, h, w)
    return Warp(warped=warped.to(src.dtype), visible=visible, flow=flow, depth=depth)


def warp_image(image: torch.Tensor, depth: torch.Tensor, rel_pose: torch.Tensor, intrinsics: Any, fill: bool = True,
               crack_radius: int = 2, mode: str = "bicubic", depth_tolerance: float = 0.1, guided: bool = False,
               **kwargs) -> Warp:
    """The current frame (B, 3, H, W) in [0, 1] seen from `rel_pose`, as the world model's prior uses it:
    the depth is forward-splatted to the target pose (z-buffered, `forward_warp`), its magnification
    cracks are closed (`close_depth_cracks`), and the colours are then sampled backwards from the
    current frame (`backward_sample`), so they stay as sharp as a bilinear resampling, and
    disocclusions are rejected by the occlusion test. With `fill`, holes are pull-push filled (the
    `visible` mask still says which pixels were seen).

    Measured on 32 seen test samples at t+4 with the recorded depth: splatting the colours
    themselves left 40 % of the pixels as holes (cracks) and kept 0.55 of the real frames' gradient
    energy after filling (docs/results.md, "geometric prior")."""
    b, c, h, w = image.shape
    check_depth(depth, b, *depth.shape[1:])
    if guided and depth.shape[-2:] != (h, w):
        depth = guided_upsample_depth(depth, image)
    splat = forward_warp(depth.new_zeros(b, 1, h, w), depth, rel_pose, intrinsics, values=False, **kwargs)
    tgt = close_depth_cracks(splat.depth, crack_radius) if crack_radius > 0 else splat.depth
    wp = backward_sample(image, depth, tgt, rel_pose, intrinsics, mode=mode, depth_tolerance=depth_tolerance)
    if mode in ("bicubic", "lanczos", "bicubic_depth", "lanczos_depth"):
        wp.warped = wp.warped.clamp(0.0, 1.0)  # overshoot of the cubic / Lanczos kernels
    if fill:
        wp.warped = fill_holes(wp.warped, wp.visible).clamp(0.0, 1.0)
    return wp


def composite(generated: torch.Tensor, warped: torch.Tensor, visible: torch.Tensor, feather: int = 1) -> torch.Tensor:
    """The warped frame where it is visible, the generated one in the holes: (B, 3, H, W) each,
    visible (B, 1, H, W). The mask is eroded by `feather` pixels and then box-blurred by as many, so
    the seam runs inside the visible region and blends over 2 * feather + 1 pixels (splat edges are
    the least reliable pixels of a warp)."""
    if generated.shape != warped.shape or visible.shape != (warped.shape[0], 1, *warped.shape[2:]):
        raise ValueError(f"warp: composite needs two (B, 3, H, W) frames and a (B, 1, H, W) mask, got "
                         f"{tuple(generated.shape)}, {tuple(warped.shape)}, {tuple(visible.shape)}")
    a = visible.float()
    if feather > 0:
        k = 2 * feather + 1
        a = -F.max_pool2d(-a, k, stride=1, padding=feather)  # erode
        a = F.avg_pool2d(F.pad(a, (feather,) * 4, mode="replicate"), k, stride=1)  # blur
    return a * warped + (1.0 - a) * generated


def estimate_depth_scale(frame: torch.Tensor, next_frame: torch.Tensor, depth: torch.Tensor, rel_pose: torch.Tensor, intrinsics: Any,
                         scales: torch.Tensor | None = None) -> float:
    """Metric scale of a relative depth map from odometry: the factor s for which warping `frame`
    (3, H, W) by s * `depth` (H, W) to the recorded pose `rel_pose` (3,) (metres / radians, the
    robot's odometry to the frame after) best explains `next_frame` (3, H, W), by mean absolute
    photometric error (pixels the warp leaves empty cost as much as predicting the mean colour). A log-spaced grid (default 1/16 .. 16,
    64 values) is searched; the motion must include a translation (a pure rotation does not see
    depth, and this raises). For Depth Anything pseudo-labels that are relative (navwm-label)."""
    if float(torch.linalg.vector_norm(rel_pose[:2])) < 1e-3:
        raise ValueError("warp: estimate_depth_scale needs a translation between the two frames (a rotation does not see depth)")
    if scales is None:
        scales = torch.logspace(-4, 4, 64, base=2.0)
    n = len(scales)
    d = depth[None].expand(n, -1, -1) * scales[:, None, None].to(depth)
    wp = forward_warp(frame[None].expand(n, -1, -1, -1), d, rel_pose[None].expand(n, -1), intrinsics)
    # Pixels the warp leaves empty cost what knowing nothing costs (next_frame against its mean colour),
    # so a scale that pushes everything behind the camera or out of view cannot win with no error.
    blind = (next_frame - next_frame.mean((1, 2), keepdim=True)).abs().mean()
    diff = (wp.warped - next_frame[None]).abs().mean(1, keepdim=True)  # (n, 1, H, W)
    err = (diff * wp.visible + blind * (1.0 - wp.visible)).flatten(1).mean(1)
    return float(scales[int(err.argmin())])
