"""GeoTransformer-style geometric encoding and decoder blocks (batched torch).

Geometric structure embedding (Qin et al. 2022): for a point pair (i, j) the sinusoidal
embedding of the distance d_ij / sigma_d plus the max over the ``angle_k`` nearest neighbours x
of i of the sinusoidal embedding of the angle between (p_x - p_i) and (p_j - p_i), / sigma_a.
It depends on distances and angles only, so it is invariant to rigid motions of the cloud.
Pairs are restricted to a neighbourhood ``pair_idx`` (B, N, K): all points (coarse) or k-NN (fine).
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from regtool.geometry.frames import gather_neighbours, knn_indices


def sinusoidal_embedding(x: torch.Tensor, dim: int) -> torch.Tensor:
    """x (...,) -> (..., dim) interleaved [sin, cos] at geometric frequencies (Transformer PE)."""
    freqs = torch.exp(torch.arange(0, dim, 2, device=x.device, dtype=x.dtype) * (-math.log(10000.0) / dim))
    phase = x[..., None] * freqs
    return torch.stack([phase.sin(), phase.cos()], dim=-1).flatten(-2)


def all_pairs_index(batch: int, n: int, device) -> torch.Tensor:
    """(B, N, N) int64: every point is a neighbour of every point."""
    return torch.arange(n, device=device).expand(batch, n, n)


def _interp_table(table: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """table (T, C), pos (...,) fractional row positions in [0, T - 1] -> (..., C) linear interpolation."""
    i0 = pos.floor().long().clamp(0, table.shape[0] - 2)
    frac = (pos - i0.to(pos.dtype))[..., None]
    return table[i0] * (1 - frac) + table[i0 + 1] * frac


class GeometricStructureEmbedding(nn.Module):
    """points (B, N, 3) (GRF-normalised units), pair_idx (B, N, K) -> (B, N, K, dim) pair embedding.

    ``r_ij = W_d sin(d_ij / sigma_d) + max_x W_a sin(angle_ijx / sigma_a)``. Both terms are smooth
    functions of ONE scalar, so each forward tabulates them (``table_bins`` samples of distance in
    [0, max_distance] and of angle in [0, pi]) and interpolates linearly: the same embedding, to
    ~1e-4 relative, without a (pairs x dim x dim) matmul per pair."""

    def __init__(self, dim: int, sigma_d: float, sigma_a_deg: float, angle_k: int,
                 max_distance: float = 4.0, table_bins: int = 1024):
        super().__init__()
        self.dim, self.sigma_d, self.angle_k = dim, sigma_d, angle_k
        self.factor_a = 180.0 / (sigma_a_deg * math.pi)
        self.max_distance, self.table_bins = max_distance, table_bins
        self.proj_d = nn.Linear(dim, dim)
        self.proj_a = nn.Linear(dim, dim)

    def _tables(self, dtype, device):
        x = torch.linspace(0.0, 1.0, self.table_bins, dtype=dtype, device=device)
        t_d = self.proj_d(sinusoidal_embedding(x * (self.max_distance / self.sigma_d), self.dim).to(self.proj_d.weight.dtype))
        t_a = self.proj_a(sinusoidal_embedding(x * (math.pi * self.factor_a), self.dim).to(self.proj_a.weight.dtype))
        return t_d, t_a

    def forward(self, points: torch.Tensor, pair_idx: torch.Tensor) -> torch.Tensor:
        t_d, t_a = self._tables(points.dtype, points.device)
        scale = (self.table_bins - 1)
        v_j = gather_neighbours(points, pair_idx) - points[:, :, None]      # (B, N, K, 3)
        dist = v_j.norm(dim=-1).clamp(max=self.max_distance)
        emb = _interp_table(t_d, dist * (scale / self.max_distance))
        if self.angle_k > 0:
            anchor_idx = knn_indices(points, self.angle_k + 1)[:, :, 1:]   # drop the point itself
            v_x = gather_neighbours(points, anchor_idx) - points[:, :, None]  # (B, N, A, 3)
            v_j_ = v_j[:, :, :, None]                                      # (B, N, K, 1, 3)
            v_x_ = v_x[:, :, None]                                         # (B, N, 1, A, 3)
            sin = torch.linalg.cross(v_x_, v_j_).norm(dim=-1)
            cos = (v_x_ * v_j_).sum(dim=-1)
            angle = torch.atan2(sin, cos)                                  # (B, N, K, A) in [0, pi]
            emb = emb + _interp_table(t_a, angle * (scale / math.pi)).amax(dim=3)
        return emb


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim * mult), nn.GELU(), nn.Linear(dim * mult, dim))

    def forward(self, x):
        return self.net(x)


class GeometricSelfAttention(nn.Module):
    """Self-attention over each point's neighbourhood with the geometric embedding in the keys:
    ``e_ij = q_i . (k_j + W_r r_ij) / sqrt(d_h)``. x (B, N, C), pair_idx (B, N, K), pair_emb
    (B, N, K, C). Computed as ``(W_r^T q_i) . r_ij`` per head (a bias of W_r would add a constant
    per row, which the softmax ignores), so no (pairs x C x C) projection is materialised."""

    def __init__(self, dim: int, heads: int, geo_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj_r = nn.Linear(geo_dim or dim, dim, bias=False)
        self.out = nn.Linear(dim, dim)

    def forward(self, x, pair_idx, pair_emb):
        B, N, C = x.shape
        h, dh = self.heads, C // self.heads
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        K = pair_idx.shape[-1]
        dense = K == N and bool((pair_idx[0, 0] == torch.arange(N, device=x.device)).all())
        qh = q.view(B, N, h, dh)
        q_r = torch.einsum("bihd,hdc->bihc", qh, self.proj_r.weight.view(h, dh, -1))   # W_r^T q
        if dense:   # all pairs: plain matmuls, no gather
            kh, vh = k.view(B, N, h, dh), v.view(B, N, h, dh)
            scores = torch.einsum("bihd,bjhd->bhij", qh, kh) + torch.einsum("bihc,bijc->bhij", q_r, pair_emb)
            attn = (scores / math.sqrt(dh)).softmax(dim=-1)
            out = torch.einsum("bhij,bjhd->bihd", attn, vh)
        else:
            kh = gather_neighbours(k, pair_idx).view(B, N, K, h, dh)
            vh = gather_neighbours(v, pair_idx).view(B, N, K, h, dh)
            scores = torch.einsum("bihd,bikhd->bihk", qh, kh) + torch.einsum("bihc,bikc->bihk", q_r, pair_emb)
            out = torch.einsum("bihk,bikhd->bihd", (scores / math.sqrt(dh)).softmax(dim=-1), vh)
        return self.out(out.reshape(B, N, C))


class CrossAttention(nn.Module):
    """x (B, N, C) attends to y (B, M, C) (multi-head, no positional terms) -> (B, N, C)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x, y):
        B, N, C = x.shape
        h = self.heads
        q = self.q(x).view(B, N, h, C // h).transpose(1, 2)
        k, v = self.kv(y).view(B, y.shape[1], 2, h, C // h).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.out(out.transpose(1, 2).reshape(B, N, C))


class GeoTransformerBlock(nn.Module):
    """One decoder block: geometric self-attention in each view, then cross-attention between the
    views (one module used both ways); post-norm residuals with FFNs as in GeoTransformer.

    Each view's tokens are (B, N + 1, C): N points then the background (dustbin) token, which
    skips self-attention (it has no position) and joins the cross-attention and FFNs."""

    def __init__(self, dim: int, heads: int, ffn_mult: int, geo_dim: int | None = None):
        super().__init__()
        self.self_attn = GeometricSelfAttention(dim, heads, geo_dim)
        self.norm_s = nn.LayerNorm(dim)
        self.ffn_s = FeedForward(dim, ffn_mult)
        self.norm_s2 = nn.LayerNorm(dim)
        self.cross_attn = CrossAttention(dim, heads)
        self.norm_c = nn.LayerNorm(dim)
        self.ffn_c = FeedForward(dim, ffn_mult)
        self.norm_c2 = nn.LayerNorm(dim)

    def _self(self, x, pair_idx, pair_emb):
        pts, bg = x[:, :-1], x[:, -1:]
        pts = self.norm_s(pts + self.self_attn(pts, pair_idx, pair_emb))
        x = torch.cat([pts, bg], dim=1)
        return self.norm_s2(x + self.ffn_s(x))

    def _cross(self, x, y):
        x = self.norm_c(x + self.cross_attn(x, y))
        return self.norm_c2(x + self.ffn_c(x))

    def forward(self, x_q, x_r, geo_q, geo_r):
        """x_q (B, Nq + 1, C), x_r (B, Nr + 1, C); geo_* = (pair_idx, pair_emb) of that view."""
        x_q = self._self(x_q, *geo_q)
        x_r = self._self(x_r, *geo_r)
        return self._cross(x_q, x_r), self._cross(x_r, x_q)
