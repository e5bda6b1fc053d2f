"""Bidirectional Mamba encoder of NavWM (paper section 3.2, "Bidirectional Mamba backbone").

The backbone encodes [latent world tokens ; context-frame tokens ; current-frame tokens ; goal
tokens] (B, L, D) into tokens of the same shape. Each layer is

    h = RMSNorm(x)
    x = x + merge(MambaMixer_fwd(h), flip(MambaMixer_bwd(flip(h))))     merge: sum or concat+linear
    x = x + MLP(RMSNorm(x))

so every output token sees the whole sequence (a causal scan one way, the reversed scan the other
way, with separate weights). `MambaMixer` is a Mamba-2 block (Dao & Gu, 2024): one input
projection to [z, x, B, C, dt], a causal depthwise conv1d over [x, B, C], SiLU, the selective
scan of `navwm.model.ssm` with dt = softplus(dt + dt_bias) and A = -exp(A_log), an RMSNorm gated
by SiLU(z), and an output projection.

Dimension letters: B batch, L tokens, D d_model, E = expand * D inner channels, H = E / headdim
heads, P headdim, G groups of B/C, N d_state.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F

from navwm.model.ssm import SCAN_IMPLS, selective_scan

MERGE_MODES: tuple[str, ...] = ("add", "concat")


@dataclass(frozen=True)
class MambaConfig:
    """Sizes of one bidirectional Mamba layer; shared by all layers of a `BiMambaEncoder`."""

    d_model: int
    d_state: int = 16
    expand: int = 2
    headdim: int = 32
    ngroups: int = 1
    d_conv: int = 4
    chunk_size: int = 64
    scan_impl: str = "auto"  # "auto" | "ref" | "chunked" | "cuda", see navwm.model.ssm
    bidirectional_merge: str = "add"  # "add" | "concat"
    mlp_ratio: int = 2  # hidden width of the per-layer MLP, in units of d_model
    norm_eps: float = 1e-5
    dt_min: float = 1e-3  # dt at init is log-uniform in [dt_min, dt_max] (Mamba default)
    dt_max: float = 1e-1
    dt_init_floor: float = 1e-4
    A_init_min: float = 1.0  # A = -uniform[A_init_min, A_init_max] at init (Mamba-2 default)
    A_init_max: float = 16.0

    def __post_init__(self) -> None:
        for name in ("d_model", "d_state", "expand", "headdim", "ngroups", "d_conv", "chunk_size", "mlp_ratio"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"MambaConfig.{name} must be a positive int, got {value!r}")
        if self.d_inner % self.headdim != 0:
            raise ValueError(
                f"MambaConfig: expand * d_model = {self.d_inner} must be divisible by headdim {self.headdim}"
            )
        if self.nheads % self.ngroups != 0:
            raise ValueError(f"MambaConfig: nheads {self.nheads} must be divisible by ngroups {self.ngroups}")
        if self.scan_impl not in SCAN_IMPLS:
            raise ValueError(f"MambaConfig.scan_impl must be one of {SCAN_IMPLS}, got {self.scan_impl!r}")
        if self.bidirectional_merge not in MERGE_MODES:
            raise ValueError(
                f"MambaConfig.bidirectional_merge must be one of {MERGE_MODES}, got {self.bidirectional_merge!r}"
            )
        if not self.norm_eps > 0:
            raise ValueError(f"MambaConfig.norm_eps must be > 0, got {self.norm_eps!r}")
        if not 0 < self.dt_min <= self.dt_max:
            raise ValueError(f"MambaConfig: need 0 < dt_min <= dt_max, got {self.dt_min}, {self.dt_max}")
        if not 0 < self.dt_init_floor:
            raise ValueError(f"MambaConfig.dt_init_floor must be > 0, got {self.dt_init_floor!r}")
        if not 0 < self.A_init_min <= self.A_init_max:
            raise ValueError(
                f"MambaConfig: need 0 < A_init_min <= A_init_max, got {self.A_init_min}, {self.A_init_max}"
            )

    @property
    def d_inner(self) -> int:
        return self.expand * self.d_model

    @property
    def nheads(self) -> int:
        return self.d_inner // self.headdim

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "MambaConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"MambaConfig: unknown keys {sorted(unknown)}")
        return cls(**data)


class GatedRMSNorm(nn.Module):
    """RMSNorm(y * SiLU(z)) * weight: Mamba-2's output norm (gate applied before normalising)."""

    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        # y, z (B, L, E) -> (B, L, E)
        g = y * F.silu(z)
        return g * torch.rsqrt(g.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class MambaMixer(nn.Module):
    """One Mamba-2 block over a sequence, causal in the direction it reads (left to right)."""

    def __init__(self, config: MambaConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.conv_dim = c.d_inner + 2 * c.ngroups * c.d_state  # channels of [x, B, C]
        self.in_proj = nn.Linear(c.d_model, c.d_inner + self.conv_dim + c.nheads, bias=False)
        # Depthwise causal conv: left padding d_conv-1, outputs past L are cut in forward.
        self.conv1d = nn.Conv1d(
            self.conv_dim, self.conv_dim, kernel_size=c.d_conv, groups=self.conv_dim, padding=c.d_conv - 1
        )
        self.dt_bias = nn.Parameter(torch.empty(c.nheads))
        self.A_log = nn.Parameter(torch.empty(c.nheads))
        self.D = nn.Parameter(torch.empty(c.nheads))
        self.norm = GatedRMSNorm(c.d_inner, eps=c.norm_eps)
        self.out_proj = nn.Linear(c.d_inner, c.d_model, bias=False)
        # SSM parameters are not weights to shrink: the trainer may skip decay on these.
        for p in (self.dt_bias, self.A_log, self.D):
            p._no_weight_decay = True  # type: ignore[attr-defined]
        self.reset_ssm_parameters()

    @torch.no_grad()
    def reset_ssm_parameters(self) -> None:
        """Mamba-2 init: dt log-uniform in [dt_min, dt_max], A = -uniform[A_min, A_max], D = 1."""
        c = self.config
        log_dt = torch.rand(c.nheads) * (math.log(c.dt_max) - math.log(c.dt_min)) + math.log(c.dt_min)
        dt = torch.exp(log_dt).clamp(min=c.dt_init_floor)
        # Inverse of softplus, so that softplus(dt_bias) == dt when the projected dt is 0.
        self.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.A_log.copy_(torch.log(torch.empty(c.nheads).uniform_(c.A_init_min, c.A_init_max)))
        self.D.fill_(1.0)

    def forward(self, x: torch.Tensor, scan_impl: str | None = None) -> torch.Tensor:
        # x (B, L, D) -> (B, L, D); scan_impl overrides config.scan_impl (tests, benchmarks).
        c = self.config
        bsz, length, _ = x.shape
        zxbcdt = self.in_proj(x)  # (B, L, E + E + 2GN + H)
        z, xbc, dt = torch.split(zxbcdt, [c.d_inner, self.conv_dim, c.nheads], dim=-1)
        xbc = self.conv1d(xbc.transpose(1, 2))[..., :length].transpose(1, 2)  # (B, L, E + 2GN) causal
        if xbc.dtype == torch.bfloat16:
            # SiLU and its backward on the transposed bfloat16 layout take the slow strided loops
            # (fwd + bwd at the stage-1 shapes 42 -> 30 ms, bit for bit the same in bfloat16). Not in
            # float32, where the vectorised loop would round some values differently.
            xbc = xbc.contiguous()
        xbc = F.silu(xbc)
        xs, b_mat, c_mat = torch.split(xbc, [c.d_inner, c.ngroups * c.d_state, c.ngroups * c.d_state], dim=-1)
        dt = F.softplus(dt + self.dt_bias)  # (B, L, H) positive step sizes
        A = -torch.exp(self.A_log.float())  # (H,) negative decay rates
        # The scan runs in float32 even under a bfloat16 autocast: its products are small batched
        # matmuls whose casts cost more than they save here, and exp(segment sums) of the decays would
        # lose their 8-bit-mantissa precision. The projections around it stay in low precision.
        with torch.autocast(device_type=x.device.type, enabled=False):
            y = selective_scan(
                xs.reshape(bsz, length, c.nheads, c.headdim).float(),  # (B, L, H, P)
                dt.float(),
                A,
                b_mat.reshape(bsz, length, c.ngroups, c.d_state).float(),  # (B, L, G, N)
                c_mat.reshape(bsz, length, c.ngroups, c.d_state).float(),  # (B, L, G, N)
                D=self.D,
                chunk_size=c.chunk_size,
                impl=scan_impl or c.scan_impl,
            )  # (B, L, H, P)
        y = self.norm(y.reshape(bsz, length, c.d_inner), z)  # (B, L, E)
        return self.out_proj(y)  # (B, L, D)


class BiMambaLayer(nn.Module):
    """Pre-norm bidirectional Mamba sub-block plus an MLP sub-block, both residual."""

    def __init__(self, config: MambaConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.norm = nn.RMSNorm(d, eps=config.norm_eps)
        self.mixer_fwd = MambaMixer(config)
        self.mixer_bwd = MambaMixer(config)
        self.merge = nn.Linear(2 * d, d) if config.bidirectional_merge == "concat" else None
        self.norm_mlp = nn.RMSNorm(d, eps=config.norm_eps)
        self.mlp = nn.Sequential(
            nn.Linear(d, config.mlp_ratio * d), nn.GELU(), nn.Linear(config.mlp_ratio * d, d)
        )

    def forward(self, x: torch.Tensor, scan_impl: str | None = None) -> torch.Tensor:
        # x (B, L, D) -> (B, L, D)
        h = self.norm(x)  # (B, L, D)
        fwd = self.mixer_fwd(h, scan_impl)  # (B, L, D): token i sees tokens <= i
        bwd = self.mixer_bwd(h.flip(1), scan_impl).flip(1)  # (B, L, D): token i sees tokens >= i
        if self.merge is None:
            mixed = fwd + bwd
        else:
            mixed = self.merge(torch.cat([fwd, bwd], dim=-1))  # (B, L, 2D) -> (B, L, D)
        x = x + mixed
        return x + self.mlp(self.norm_mlp(x))  # (B, L, D)


class BiMambaEncoder(nn.Module):
    """Stack of `n_layers` BiMambaLayer and a final RMSNorm: (B, L, D) -> (B, L, D)."""

    def __init__(self, config: MambaConfig, n_layers: int) -> None:
        super().__init__()
        if not isinstance(n_layers, int) or isinstance(n_layers, bool) or n_layers < 1:
            raise ValueError(f"BiMambaEncoder: n_layers must be a positive int, got {n_layers!r}")
        self.config = config
        self.n_layers = n_layers
        self.layers = nn.ModuleList(BiMambaLayer(config) for _ in range(n_layers))
        self.norm_f = nn.RMSNorm(config.d_model, eps=config.norm_eps)

    def forward(self, x: torch.Tensor, scan_impl: str | None = None) -> torch.Tensor:
        # x (B, L, D) -> (B, L, D)
        if x.dim() != 3 or x.shape[-1] != self.config.d_model:
            raise ValueError(
                f"BiMambaEncoder: input must be (batch, length, d_model={self.config.d_model}), "
                f"got {tuple(x.shape)}"
            )
        for layer in self.layers:
            x = layer(x, scan_impl)  # (B, L, D)
        return self.norm_f(x)  # (B, L, D)
