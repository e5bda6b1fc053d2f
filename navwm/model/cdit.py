"""Conditional Diffusion Transformer (CDiT) velocity network (paper section 3.4, eq. 7).

v_theta(z_tau, tau, F, H) predicts the rectified-flow velocity of one target frame latent:

* the noisy latent z_tau (B, C, h, w) is patchified into L = (h/p)(w/p) tokens with a fixed 2D
  sin-cos position embedding (DiT);
* the flow time tau in [0, 1] gets a sinusoidal embedding + MLP (`TimestepEmbedder`);
* the camera motion F arrives as a dense Plücker ray field (B, 6, g, g) (`navwm.model.rays`),
  encoded by a small conv net and spatially pooled (`ActionFieldEncoder`); the pooled action
  embedding is ADDED to the time embedding, c = t_emb + a_emb, and c drives AdaLN-Zero;
* the scene features H (and whatever else the caller puts in the context, e.g. the current
  frame's latent tokens) enter every block by cross-attention;
* `CDiTBlock` follows NWM's CDiT: AdaLN-modulated self-attention over the target tokens,
  AdaLN-modulated cross-attention (both the query tokens and the context are modulated), MLP,
  each residual branch gated; the gates and the final layer start at zero, so the untrained
  network outputs exactly zero.

Shapes: B batch, C latent channels, h x w latent size, p patch size, L target tokens, S context
tokens, D d_model, Dc context_dim, g ray grid size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class CDiTConfig:
    """Sizes of the CDiT velocity network; validated on construction.

    Defaults: 16x16x4 latents (64x64 frames through the KL autoencoder), 2x2 patches -> 64
    tokens, 6 blocks of width 192 with a 2x MLP: 5.5M parameters (2.5M of them AdaLN, whose cost
    is per sample, not per token) and 12 GFLOP per 32-sample forward with 80 context tokens.
    Width 256 with a 4x MLP costs 11.2M parameters and 28 GFLOP, which at the ~145 GFLOP/s of
    2 CPU cores spends the whole 1 s planning budget (8 candidates x 4 frames) on 5 Euler steps.
    `context_dim` is what the caller's context tokens carry; one shared linear maps it to d_model.
    `cond_channels` > 0 adds pixel-aligned conditioning concatenated to z_tau before the patch
    embedding: NavWM passes the current frame's latent and, with its geometric prior (issue 13), the
    latent of the current frame warped to the target pose by the predicted depth, its visibility and
    its backward flow (navwm.model.navwm.NavWM.prior). Most of a near future frame is the current
    frame moved, and a CPU-sized model learns that far faster from an aligned input than by
    cross-attention alone.
    """

    latent_channels: int = 4
    latent_size: int = 16
    patch_size: int = 2
    d_model: int = 192
    depth: int = 6
    num_heads: int = 4
    mlp_ratio: float = 2.0
    context_dim: int = 256
    ray_grid: int = 8
    ray_channels: int = 6
    time_freq_dim: int = 256
    action_hidden: int = 64
    cond_channels: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.cond_channels, int) or self.cond_channels < 0:
            raise ValueError(f"CDiTConfig.cond_channels must be an int >= 0, got {self.cond_channels!r}")
        for name in ("latent_channels", "latent_size", "patch_size", "d_model", "depth", "num_heads",
                     "context_dim", "ray_grid", "ray_channels", "time_freq_dim", "action_hidden"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"CDiTConfig.{name} must be a positive int, got {v!r}")
        if self.latent_size % self.patch_size:
            raise ValueError(f"CDiTConfig: latent_size {self.latent_size} not divisible by patch_size {self.patch_size}")
        if self.d_model % self.num_heads:
            raise ValueError(f"CDiTConfig: d_model {self.d_model} not divisible by num_heads {self.num_heads}")
        if self.time_freq_dim % 2:
            raise ValueError(f"CDiTConfig.time_freq_dim must be even, got {self.time_freq_dim}")
        if not self.mlp_ratio > 0:
            raise ValueError(f"CDiTConfig.mlp_ratio must be > 0, got {self.mlp_ratio}")

    @property
    def num_tokens(self) -> int:
        return (self.latent_size // self.patch_size) ** 2


# ---- helpers -----------------------------------------------------------------------------
def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN modulation: x (B, T, D), shift/scale (B, D) -> (B, T, D)."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


def patchify(z: torch.Tensor, p: int) -> torch.Tensor:
    """Latents (B, C, h, w) -> patch vectors (B, (h/p)(w/p), p*p*C), row-major over patches."""
    b, c, h, w = z.shape
    x = z.reshape(b, c, h // p, p, w // p, p)  # (B, C, h/p, p, w/p, p)
    x = x.permute(0, 2, 4, 3, 5, 1)  # (B, h/p, w/p, p, p, C)
    return x.reshape(b, (h // p) * (w // p), p * p * c)  # (B, L, p*p*C)


def unpatchify(x: torch.Tensor, p: int, c: int, h: int, w: int) -> torch.Tensor:
    """Inverse of `patchify`: (B, L, p*p*C) -> (B, C, h, w)."""
    b = x.shape[0]
    x = x.reshape(b, h // p, w // p, p, p, c)  # (B, h/p, w/p, p, p, C)
    x = x.permute(0, 5, 1, 3, 2, 4)  # (B, C, h/p, p, w/p, p)
    return x.reshape(b, c, h, w)  # (B, C, h, w)


def sincos_pos_embed_2d(d: int, gh: int, gw: int) -> torch.Tensor:
    """Fixed 2D sin-cos position embedding (gh*gw, d): half the channels encode the row, half the
    column, each with the 1D transformer frequencies (as in MAE / DiT)."""
    if d % 4:
        raise ValueError(f"cdit: 2D sin-cos embedding needs d_model divisible by 4, got {d}")

    def one_d(pos: torch.Tensor, dim: int) -> torch.Tensor:
        omega = 1.0 / 10000 ** (torch.arange(dim // 2, dtype=torch.float64) / (dim / 2.0))  # (dim/2,)
        ang = pos.reshape(-1, 1) * omega[None, :]  # (P, dim/2)
        return torch.cat([torch.sin(ang), torch.cos(ang)], dim=1)  # (P, dim)

    rows, cols = torch.meshgrid(torch.arange(gh, dtype=torch.float64), torch.arange(gw, dtype=torch.float64), indexing="ij")
    emb = torch.cat([one_d(rows, d // 2), one_d(cols, d // 2)], dim=1)  # (gh*gw, d)
    return emb.float()


# ---- embedders ---------------------------------------------------------------------------
class TimestepEmbedder(nn.Module):
    """Flow time tau in [0, 1] (B,) -> (B, D): sinusoidal features of 1000*tau, then an MLP.

    The 1000x stretch puts tau on the scale DiT's frequencies (max period 10^4) were made for, so
    nearby flow times still get distinct high-frequency features.
    """

    def __init__(self, d_model: int, freq_dim: int = 256, max_period: float = 10000.0, time_scale: float = 1000.0):
        super().__init__()
        self.freq_dim = freq_dim
        self.max_period = max_period
        self.time_scale = time_scale
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model))

    def frequencies(self, tau: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(self.max_period) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)  # (F/2,)
        ang = (tau.float() * self.time_scale)[:, None] * freqs[None, :]  # (B, F/2)
        return torch.cat([torch.cos(ang), torch.sin(ang)], dim=-1)  # (B, F)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        f = self.frequencies(tau).to(self.mlp[0].weight.dtype)  # (B, F)
        return self.mlp(f)  # (B, D)


class ActionFieldEncoder(nn.Module):
    """Dense camera-motion field (B, 6, g, g) -> pooled action embedding (B, D).

    Two 3x3 convs see each ray with its neighbours (so the embedding can read rotation from the
    direction pattern and translation from the moments) before the spatial mean pool the paper
    prescribes; an MLP maps the pooled vector to the AdaLN width.
    """

    def __init__(self, in_channels: int, d_model: int, hidden: int = 64):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(hidden, 2 * hidden, 3, padding=1),
            nn.SiLU(),
        )
        self.mlp = nn.Sequential(nn.Linear(2 * hidden, d_model), nn.SiLU(), nn.Linear(d_model, d_model))

    def forward(self, field: torch.Tensor) -> torch.Tensor:
        h = self.conv(field)  # (B, 2H, g, g)
        h = h.mean(dim=(2, 3))  # (B, 2H) spatial pooling
        return self.mlp(h)  # (B, D)


# ---- attention ---------------------------------------------------------------------------
class Attention(nn.Module):
    """Multi-head attention with `scaled_dot_product_attention`; self-attention when kv is None."""

    def __init__(self, d_model: int, num_heads: int, cross: bool = False):
        super().__init__()
        self.h = num_heads
        self.cross = cross
        if cross:
            self.q = nn.Linear(d_model, d_model)
            self.kv = nn.Linear(d_model, 2 * d_model)
        else:
            self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        b, t, d = x.shape
        if self.cross:
            s = kv.shape[1]
            q = self.q(x).reshape(b, t, self.h, d // self.h).transpose(1, 2)  # (B, h, T, D/h)
            k, v = self.kv(kv).reshape(b, s, 2, self.h, d // self.h).permute(2, 0, 3, 1, 4)  # (B, h, S, D/h) each
        else:
            q, k, v = self.qkv(x).reshape(b, t, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)  # (B, h, T, D/h) each
        attn_mask = mask[:, None, None, :] if mask is not None else None  # (B, 1, 1, S) True = attend
        if q.dtype == torch.bfloat16 and q.device.type == "cpu" and q.requires_grad:
            # Training under a bfloat16 autocast: the CPU flash kernel's bfloat16 backward is 3-6x slower
            # than its float32 one (forward + backward at the stage-1 shapes, one thread: 21-25 ms against
            # 3-7 ms), so attention runs in float32 on the bfloat16 projections and its output is cast
            # back. Without gradients (inference) bfloat16 stays: its forward costs the same.
            with torch.autocast(device_type="cpu", enabled=False):
                o = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=attn_mask).to(q.dtype)
        else:
            o = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # (B, h, T, D/h)
        return self.proj(o.transpose(1, 2).reshape(b, t, d))  # (B, T, D)


class CDiTBlock(nn.Module):
    """AdaLN-Zero block: self-attention over target tokens, cross-attention to context, MLP.

    c (B, D) -> 11 modulation vectors: (shift, scale, gate) for self-attention, (shift, scale) for
    the context, (shift, scale, gate) for the cross-attention queries, (shift, scale, gate) for
    the MLP. Zero-initialised, so the block starts as the identity.
    """

    N_MOD = 11

    def __init__(self, d_model: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(d_model, num_heads)
        self.norm_ctx = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.cross_attn = Attention(d_model, num_heads, cross=True)
        self.norm3 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        hidden = int(round(d_model * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(d_model, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, d_model))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, self.N_MOD * d_model))

    def forward(self, x: torch.Tensor, c: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor | None = None) -> torch.Tensor:
        (sh_sa, sc_sa, g_sa, sh_ctx, sc_ctx, sh_ca, sc_ca, g_ca, sh_mlp, sc_mlp, g_mlp) = self.adaLN_modulation(c).chunk(
            self.N_MOD, dim=-1
        )  # 11 x (B, D)
        x = x + g_sa[:, None] * self.attn(modulate(self.norm1(x), sh_sa, sc_sa))  # (B, L, D)
        ctx_m = modulate(self.norm_ctx(ctx), sh_ctx, sc_ctx)  # (B, S, D)
        x = x + g_ca[:, None] * self.cross_attn(modulate(self.norm2(x), sh_ca, sc_ca), ctx_m, ctx_mask)  # (B, L, D)
        x = x + g_mlp[:, None] * self.mlp(modulate(self.norm3(x), sh_mlp, sc_mlp))  # (B, L, D)
        return x


class FinalLayer(nn.Module):
    """AdaLN (shift, scale) + linear to patch vectors; zero-initialised."""

    def __init__(self, d_model: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(d_model, out_dim)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)  # (B, D) each
        return self.linear(modulate(self.norm(x), shift, scale))  # (B, L, p*p*C)


# ---- model -------------------------------------------------------------------------------
class CDiT(nn.Module):
    """Velocity network v_theta(z_tau, tau, F, H) of the NavWM world model (paper eq. 7)."""

    def __init__(self, config: CDiTConfig | None = None):
        super().__init__()
        self.config = cfg = config if config is not None else CDiTConfig()
        p, c, d = cfg.patch_size, cfg.latent_channels, cfg.d_model
        self.x_embedder = nn.Conv2d(c + cfg.cond_channels, d, kernel_size=p, stride=p)
        g = cfg.latent_size // p
        # Fixed, so no need to store it with the weights.
        self.register_buffer("pos_embed", sincos_pos_embed_2d(d, g, g)[None], persistent=False)  # (1, L, D)
        self.t_embedder = TimestepEmbedder(d, cfg.time_freq_dim)
        self.a_embedder = ActionFieldEncoder(cfg.ray_channels, d, cfg.action_hidden)
        # One projection of the caller's context to the block width, shared by every block.
        self.context_proj = nn.Linear(cfg.context_dim, d)
        self.blocks = nn.ModuleList([CDiTBlock(d, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.final_layer = FinalLayer(d, p * p * c)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT initialisation: Xavier linears with zero bias, N(0, 0.02) time MLP, and zero AdaLN
        modulation + zero output layer so the initial velocity is exactly 0."""

        def _basic(m: nn.Module) -> None:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

        self.apply(_basic)
        # Patch embedding is a linear layer over flattened patches.
        w = self.x_embedder.weight.data
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.x_embedder.bias)
        for lin in (self.t_embedder.mlp[0], self.t_embedder.mlp[2]):
            nn.init.normal_(lin.weight, std=0.02)
        for conv in self.a_embedder.conv:
            if isinstance(conv, nn.Conv2d):
                nn.init.kaiming_uniform_(conv.weight, a=math.sqrt(5))
                nn.init.zeros_(conv.bias)
        for lin in (self.a_embedder.mlp[0], self.a_embedder.mlp[2]):
            nn.init.normal_(lin.weight, std=0.02)
        for blk in self.blocks:
            nn.init.zeros_(blk.adaLN_modulation[-1].weight)
            nn.init.zeros_(blk.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final_layer.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final_layer.linear.weight)
        nn.init.zeros_(self.final_layer.linear.bias)

    def _check_inputs(self, z_tau, tau, ray_field, context, context_mask) -> torch.Tensor:
        cfg = self.config
        if z_tau.ndim != 4 or z_tau.shape[1:] != (cfg.latent_channels, cfg.latent_size, cfg.latent_size):
            raise ValueError(
                f"CDiT: z_tau must be (B, {cfg.latent_channels}, {cfg.latent_size}, {cfg.latent_size}), got {tuple(z_tau.shape)}"
            )
        b = z_tau.shape[0]
        tau = torch.as_tensor(tau, dtype=z_tau.dtype, device=z_tau.device)
        if tau.ndim == 0:
            tau = tau.expand(b)
        if tau.shape != (b,):
            raise ValueError(f"CDiT: tau must be a scalar or ({b},), got {tuple(tau.shape)}")
        if ray_field.ndim != 4 or ray_field.shape[0] != b or ray_field.shape[1] != cfg.ray_channels:
            raise ValueError(f"CDiT: ray_field must be ({b}, {cfg.ray_channels}, g, g), got {tuple(ray_field.shape)}")
        if context.ndim != 3 or context.shape[0] != b or context.shape[2] != cfg.context_dim:
            raise ValueError(f"CDiT: context must be ({b}, S, {cfg.context_dim}), got {tuple(context.shape)}")
        if context_mask is not None and (context_mask.shape != context.shape[:2] or context_mask.dtype != torch.bool):
            raise ValueError(f"CDiT: context_mask must be bool {tuple(context.shape[:2])}, got {context_mask.dtype} {tuple(context_mask.shape)}")
        return tau

    def forward(
        self,
        z_tau: torch.Tensor,
        tau: torch.Tensor,
        ray_field: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity (B, C, h, w) for noisy latents z_tau (B, C, h, w) at flow time tau (B,) in
        [0, 1], camera-motion field ray_field (B, 6, g, g) and context tokens (B, S, Dc).
        context_mask (B, S) bool, True = attend (optional; every row needs one True); cond
        (B, cond_channels, h, w) pixel-aligned conditioning latents when cond_channels > 0."""
        cfg = self.config
        tau = self._check_inputs(z_tau, tau, ray_field, context, context_mask)  # (B,)
        if (cond is None) != (cfg.cond_channels == 0) or (cond is not None and cond.shape != (z_tau.shape[0], cfg.cond_channels, *z_tau.shape[2:])):
            raise ValueError(f"CDiT: cond must be (B, {cfg.cond_channels}, h, w) latents iff cond_channels > 0, got {None if cond is None else tuple(cond.shape)}")
        x_in = z_tau if cond is None else torch.cat([z_tau, cond], 1)  # (B, C + Cc, h, w)
        x = self.x_embedder(x_in)  # (B, D, h/p, w/p)
        x = x.flatten(2).transpose(1, 2) + self.pos_embed  # (B, L, D)
        c = self.t_embedder(tau) + self.a_embedder(ray_field)  # (B, D)
        ctx = self.context_proj(context)  # (B, S, D)
        for blk in self.blocks:
            x = blk(x, c, ctx, context_mask)  # (B, L, D)
        x = self.final_layer(x, c)  # (B, L, p*p*C)
        return unpatchify(x, cfg.patch_size, cfg.latent_channels, cfg.latent_size, cfg.latent_size)  # (B, C, h, w)

    def num_parameters(self) -> dict[str, int]:
        """Parameter counts: total, AdaLN modulation (per-sample cost) and the rest (per-token)."""
        total = sum(p.numel() for p in self.parameters())
        ada = sum(p.numel() for n, p in self.named_parameters() if "adaLN_modulation" in n)
        return {"total": total, "adaln": ada, "other": total - ada}
