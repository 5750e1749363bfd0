"""Pose-invariant reference frames of point clouds (batched torch): global (GRF) and local (LRF).

GRF (as in UNOPose): centre = centroid, scale = max distance to the centroid, axes = principal
directions of the centred cloud with each axis' sign fixed by the third moment of the
projections (the cloud's skew), third axis = cross product (right-handed). Coordinates in the
GRF, ``(p - c) @ axes.T / radius``, do not change when the cloud moves rigidly.
LRF: the same construction on each point's k-nearest-neighbour offsets.
"""
from __future__ import annotations

import torch


def _signed_principal_axes(offsets: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """offsets (..., K, 3) centred vectors -> (..., 3, 3) rotation whose ROWS are the axes
    (largest variance first), each signed so that the sum of cubed projections is >= 0."""
    x = offsets.double()
    w = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device) if weights is None else weights.double()
    cov = (x * w[..., None]).transpose(-1, -2) @ x
    _, vecs = torch.linalg.eigh(cov)                      # ascending eigenvalues, columns
    axes = vecs.flip(-1).transpose(-1, -2)                # rows, descending
    proj = x @ axes.transpose(-1, -2)                     # (..., K, 3)
    skew = (w[..., None] * proj ** 3).sum(dim=-2)         # (..., 3)
    sign = torch.where(skew < 0, -1.0, 1.0).to(x.dtype)
    e1 = axes[..., 0, :] * sign[..., 0:1]
    e2 = axes[..., 1, :] * sign[..., 1:2]
    e3 = torch.linalg.cross(e1, e2)
    return torch.stack([e1, e2, e3], dim=-2).to(offsets.dtype)


def global_reference_frame(points: torch.Tensor):
    """points (B, N, 3) any frame, metres -> (centre (B, 3), axes (B, 3, 3) rows, radius (B,)).

    Express points in the GRF with ``to_frame(points, centre, axes, radius)``."""
    centre = points.mean(dim=1)
    offsets = points - centre[:, None]
    radius = offsets.norm(dim=-1).amax(dim=1).clamp_min(1e-9)
    return centre, _signed_principal_axes(offsets), radius


def to_frame(points: torch.Tensor, centre: torch.Tensor, axes: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """points (B, N, 3), centre (B, 3), axes (B, 3, 3) rows, scale (B,) -> (B, N, 3)
    ``(p - c) @ axes.T / scale``."""
    return (points - centre[:, None]) @ axes.transpose(1, 2) / scale[:, None, None]


def knn_indices(points: torch.Tensor, k: int) -> torch.Tensor:
    """points (B, N, 3) -> (B, N, k) int64 indices of each point's k nearest neighbours
    (the point itself first)."""
    k = min(k, points.shape[1])
    dist = torch.cdist(points, points)
    return dist.topk(k, dim=-1, largest=False).indices


def gather_neighbours(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), idx (B, M, K) -> (B, M, K, C)."""
    B, M, K = idx.shape
    flat = idx.reshape(B, M * K)
    out = torch.gather(values, 1, flat[..., None].expand(-1, -1, values.shape[-1]))
    return out.reshape(B, M, K, values.shape[-1])


def local_reference_frames(points: torch.Tensor, nbr_idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, 3), nbr_idx (B, N, K) -> (B, N, 3, 3) per-point LRF (rows = axes)."""
    offsets = gather_neighbours(points, nbr_idx) - points[:, :, None]
    return _signed_principal_axes(offsets)


def lrf_neighbourhood(points: torch.Tensor, nbr_idx: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """points (B, N, 3), nbr_idx (B, N, K), scale (B,) -> (B, N, K, 3) neighbour offsets
    expressed in each point's LRF and divided by ``scale``: a rigid-motion-invariant local shape."""
    offsets = gather_neighbours(points, nbr_idx) - points[:, :, None]
    lrf = _signed_principal_axes(offsets)
    return offsets @ lrf.transpose(-1, -2) / scale[:, None, None, None]


def mean_spacing(points: torch.Tensor) -> torch.Tensor:
    """points (B, N, 3) -> (B,) mean distance of each point to its nearest other point."""
    d = torch.cdist(points, points)
    d = d + torch.eye(points.shape[1], device=points.device, dtype=points.dtype) * 1e9
    return d.amin(dim=2).mean(dim=1)
