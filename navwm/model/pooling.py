"""Attentional pooling of the encoded history (paper section 3.2, "Attentional Pooling Layer").

The Bidirectional Mamba backbone returns one token per input token; the world model and the
heads only need a fixed number H of scene tokens. A set of H learned queries cross-attends to the
encoded tokens (padding tokens excluded by an optional key padding mask), then a feed-forward
refines the pooled tokens; both sub-blocks are pre-norm and residual:

    q   = queries + MHA(LN(queries), LN(tokens), LN(tokens))
    out = q + MLP(LN(q))

Dimension letters: B batch, L encoded tokens, D d_model, H number of queries (pooled tokens).
"""

from __future__ import annotations

import torch
import torch.nn as nn


class AttentionalPooling(nn.Module):
    """Compress (B, L, D) tokens into (B, num_queries, D) by learned-query cross-attention."""

    def __init__(self, d_model: int, num_queries: int, num_heads: int, mlp_ratio: int = 2) -> None:
        super().__init__()
        for name, value in (("d_model", d_model), ("num_queries", num_queries), ("num_heads", num_heads),
                            ("mlp_ratio", mlp_ratio)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"AttentionalPooling: {name} must be a positive int, got {value!r}")
        if d_model % num_heads != 0:
            raise ValueError(f"AttentionalPooling: d_model {d_model} must be divisible by num_heads {num_heads}")
        self.d_model = d_model
        self.num_queries = num_queries
        # Small init: queries start near-identical, attention near-uniform, then specialise.
        self.queries = nn.Parameter(torch.randn(num_queries, d_model) * 0.02)
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_kv = nn.LayerNorm(d_model)
        self.attn = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, mlp_ratio * d_model), nn.GELU(), nn.Linear(mlp_ratio * d_model, d_model)
        )

    def forward(self, tokens: torch.Tensor, key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        # tokens (B, L, D), key_padding_mask (B, L) bool, True = padding to ignore -> (B, H, D)
        if tokens.dim() != 3 or tokens.shape[-1] != self.d_model:
            raise ValueError(
                f"AttentionalPooling: tokens must be (batch, length, d_model={self.d_model}), "
                f"got {tuple(tokens.shape)}"
            )
        bsz, length, _ = tokens.shape
        if key_padding_mask is not None:
            if key_padding_mask.shape != (bsz, length) or key_padding_mask.dtype != torch.bool:
                raise ValueError(
                    f"AttentionalPooling: key_padding_mask must be a bool tensor of shape {(bsz, length)}, "
                    f"got {key_padding_mask.dtype} {tuple(key_padding_mask.shape)}"
                )
            # A row with every token masked would make the softmax NaN; that is a caller bug.
            if bool(key_padding_mask.all(dim=1).any()):
                raise ValueError("AttentionalPooling: key_padding_mask masks every token of some sample")
        q = self.queries.unsqueeze(0).expand(bsz, -1, -1)  # (B, H, D)
        kv = self.norm_kv(tokens)  # (B, L, D)
        attended, _ = self.attn(
            self.norm_q(q), kv, kv, key_padding_mask=key_padding_mask, need_weights=False
        )  # (B, H, D)
        q = q + attended  # (B, H, D)
        return q + self.mlp(self.norm_mlp(q))  # (B, H, D)
