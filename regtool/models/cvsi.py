"""Cross-view semantic interaction (CVSI) over image tokens.

Tokens X (B, M, C_backbone) of each view are projected to a low dimension d (linear), then L
blocks of bidirectional multi-head cross-attention update them. One block, query branch:

    Xq_bar = LN(Xq), Xr_bar = LN(Xr)
    dXq = softmax((Xq_bar Wq)(Xr_bar Wk)^T / sqrt(d_h)) (Xr_bar Wv)
    Xq <- Xq + dXq + FFN(LN(Xq + dXq))

and the reference branch the same way with the roles swapped. ``shared=True`` uses the SAME
block for both directions (the paper's shared cross-attention); ``shared=False`` gives each
direction its own block (ablation). With ``enabled=False`` (or L = 0) only the projection runs.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class CVSIBlock(nn.Module):
    """x (B, M, d) attends to other (B, M', d) -> updated x (B, M, d)."""

    def __init__(self, dim: int, heads: int, ffn_mult: int):
        super().__init__()
        self.heads = heads
        self.norm_in = nn.LayerNorm(dim)
        self.w_q = nn.Linear(dim, dim, bias=False)
        self.w_k = nn.Linear(dim, dim, bias=False)
        self.w_v = nn.Linear(dim, dim, bias=False)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, dim * ffn_mult), nn.GELU(), nn.Linear(dim * ffn_mult, dim))

    def forward(self, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        B, M, d = x.shape
        h = self.heads
        x_bar, o_bar = self.norm_in(x), self.norm_in(other)
        q = self.w_q(x_bar).view(B, M, h, d // h).transpose(1, 2)
        k = self.w_k(o_bar).view(B, -1, h, d // h).transpose(1, 2)
        v = self.w_v(o_bar).view(B, -1, h, d // h).transpose(1, 2)
        delta = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, M, d)
        x_mid = x + delta
        return x_mid + self.ffn(self.norm_ffn(x_mid))


class CVSI(nn.Module):
    """tokens_q (B, M, C_in), tokens_r (B, M', C_in) -> (X~q (B, M, d), X~r (B, M', d))."""

    def __init__(self, in_dim: int, dim: int, blocks: int, heads: int, ffn_mult: int,
                 shared: bool = True, enabled: bool = True):
        super().__init__()
        self.input_proj = nn.Linear(in_dim, dim)
        n = blocks if enabled else 0
        self.blocks_q = nn.ModuleList(CVSIBlock(dim, heads, ffn_mult) for _ in range(n))
        self.blocks_r = self.blocks_q if shared else nn.ModuleList(CVSIBlock(dim, heads, ffn_mult) for _ in range(n))
        self.shared = shared

    def project(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, M, C_in) backbone tokens -> (B, M, d) low-dimensional tokens (per view; cacheable)."""
        return self.input_proj(tokens)

    def interact(self, x_q: torch.Tensor, x_r: torch.Tensor):
        """Projected tokens (B, M, d), (B, M', d) -> cross-view enhanced tokens, same shapes."""
        for block_q, block_r in zip(self.blocks_q, self.blocks_r):
            x_q, x_r = block_q(x_q, x_r), block_r(x_r, x_q)
        return x_q, x_r

    def forward(self, tokens_q, tokens_r):
        return self.interact(self.project(tokens_q), self.project(tokens_r))
