"""PreparedView -> model inputs (crop, sampled coarse/fine points and their crop pixels).

The one input builder used by the ``cvsi`` backend and by training:

    q = view_inputs(query_view, config, seed)      # dict of tensors without batch dimension
    batch = collate([pair_inputs(q, r)])           # dict of (B, ...) tensors for the model
"""
from __future__ import annotations

import numpy as np
import torch

from regtool.geometry.sampling import farthest_point_indices
from regtool.models.config import ModelConfig
from regtool.models.crops import crop_view

VIEW_KEYS = ("pts_c", "uv_c", "pts_f", "uv_f")


def sample_indices(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n,) int64 indices: farthest point sampling; when the view has fewer than n points, all of
    them plus seeded repeats (the model needs a fixed N)."""
    idx = farthest_point_indices(points, n, seed=seed)
    if len(idx) < n:
        extra = np.random.default_rng(seed).choice(len(points), size=n - len(idx), replace=True)
        idx = np.concatenate([idx, extra])
    return idx.astype(np.int64)


def view_inputs(view, config: ModelConfig, seed: int = 0, crop=None, fine: bool = True) -> dict:
    """PreparedView (points metres camera frame, pixels, rgb, mask) -> dict with
    crop (3, S, S) float32 in [0, 1], pts_c (N_c, 3) float32 metres, uv_c (N_c, 2) crop pixels,
    idx_c (N_c,) indices into view.points, and pts_f / uv_f / idx_f for the fine stage (unless
    ``fine`` is False: a coarse-only model at inference needs none).
    ``crop``: a precomputed ViewCrop of this view (else made here)."""
    crop = crop if crop is not None else crop_view(view, size=config.crop_size)
    out = {"crop": crop.image}
    stages = (("c", config.n_coarse, seed),) + ((("f", config.n_fine, seed + 1),) if fine else ())
    for stage, n, s in stages:
        idx = sample_indices(view.points, n, s)
        out[f"idx_{stage}"] = torch.from_numpy(idx)
        out[f"pts_{stage}"] = torch.from_numpy(view.points[idx]).float()
        out[f"uv_{stage}"] = torch.from_numpy(crop.uv[idx]).float()
    return out


def pair_inputs(query: dict, ref: dict) -> dict:
    """Two view_inputs dicts -> one pair dict with the model's keys (crop_q, pts_c_q, ..., crop_r, ...)."""
    out = {}
    for side, d in (("q", query), ("r", ref)):
        for k, v in d.items():
            out[f"{k}_{side}"] = v
    return out


def collate(pairs: list[dict]) -> dict:
    """list of pair dicts (same keys, tensors) -> dict of stacked (B, ...) tensors; non-tensor
    values become lists."""
    out = {}
    for k in pairs[0]:
        vals = [p[k] for p in pairs]
        out[k] = torch.stack([torch.as_tensor(v) for v in vals]) if isinstance(vals[0], (torch.Tensor, np.ndarray)) else vals
    return out


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
