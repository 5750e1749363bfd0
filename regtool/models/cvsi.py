"""Cross-view semantic interaction (CVSI) over image tokens.

Tokens X (B, M, C_backbone) of each view are projected to a low dimension d (linear), then L
blocks of bidirectional multi-head cross-attention update them. One block, query branch:

    Xq_bar = LN(Xq), Xr_bar = LN(Xr)
    dXq = g_att * softmax((Xq_bar Wq)(Xr_bar Wk)^T / sqrt(d_h)) (Xr_bar Wv)
    Xq <- Xq + dXq + g_ffn * FFN(LN(Xq + dXq))

and the reference branch the same way with the roles swapped. ``shared=True`` uses the SAME
block for both directions (the paper's shared cross-attention); ``shared=False`` gives each
direction its own block (ablation). With ``enabled=False`` (or L = 0) only the projection runs.

g_att, g_ffn are per-channel LayerScale gates initialised to ``gate_init`` (0 by default): at
initialisation every block is the identity, so switching CVSI on does not change what the
decoder sees until training opens the gates (``gate_init=None``: no gates, the first release).
``input_norm`` puts a LayerNorm after the input projection, so the residual stream has unit
scale per token instead of the small norm of a projection of L2-normalised backbone stages.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class CVSIBlock(nn.Module):
    """x (B, M, d) attends to other (B, M', d) -> updated x (B, M, d)."""

    def __init__(self, dim: int, heads: int, ffn_mult: int, gate_init: float | None = 0.0):
        super().__init__()
        self.heads = heads
        self.norm_in = nn.LayerNorm(dim)
        self.w_q = nn.Linear(dim, dim, bias=False)
        self.w_k = nn.Linear(dim, dim, bias=False)
        self.w_v = nn.Linear(dim, dim, bias=False)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, dim * ffn_mult), nn.GELU(), nn.Linear(dim * ffn_mult, dim))
        if gate_init is None:
            self.gate_att = self.gate_ffn = None
        else:
            self.gate_att = nn.Parameter(torch.full((dim,), float(gate_init)))
            self.gate_ffn = nn.Parameter(torch.full((dim,), float(gate_init)))

    def forward(self, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        B, M, d = x.shape
        h = self.heads
        x_bar, o_bar = self.norm_in(x), self.norm_in(other)
        q = self.w_q(x_bar).view(B, M, h, d // h).transpose(1, 2)
        k = self.w_k(o_bar).view(B, -1, h, d // h).transpose(1, 2)
        v = self.w_v(o_bar).view(B, -1, h, d // h).transpose(1, 2)
        delta = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, M, d)
        if self.gate_att is not None:
            delta = self.gate_att * delta
        x_mid = x + delta
        update = self.ffn(self.norm_ffn(x_mid))
        if self.gate_ffn is not None:
            update = self.gate_ffn * update
        return x_mid + update


class CVSI(nn.Module):
    """tokens_q (B, M, C_in), tokens_r (B, M', C_in) -> (X~q (B, M, d), X~r (B, M', d))."""

    def __init__(self, in_dim: int, dim: int, blocks: int, heads: int, ffn_mult: int,
                 shared: bool = True, enabled: bool = True, gate_init: float | None = 0.0,
                 input_norm: bool = True):
        super().__init__()
        self.input_proj = nn.Linear(in_dim, dim)
        self.input_norm = nn.LayerNorm(dim) if input_norm else None
        n = blocks if enabled else 0

        def make_blocks():
            return nn.ModuleList(CVSIBlock(dim, heads, ffn_mult, gate_init) for _ in range(n))

        self.blocks_q = make_blocks()
        self.blocks_r = self.blocks_q if shared else make_blocks()
        self.shared = shared

    def project(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, M, C_in) backbone tokens -> (B, M, d) low-dimensional tokens (per view; cacheable)."""
        x = self.input_proj(tokens)
        return x if self.input_norm is None else self.input_norm(x)

    def interact(self, x_q: torch.Tensor, x_r: torch.Tensor):
        """Projected tokens (B, M, d), (B, M', d) -> cross-view enhanced tokens, same shapes."""
        for block_q, block_r in zip(self.blocks_q, self.blocks_r):
            x_q, x_r = block_q(x_q, x_r), block_r(x_r, x_q)
        return x_q, x_r

    def forward(self, tokens_q, tokens_r):
        return self.interact(self.project(tokens_q), self.project(tokens_r))
