"""Pair (regtool.data.pairs.Pair) -> one training sample: model inputs + ground-truth fields.

The model inputs are built exactly as at inference (``regtool.preprocess.prepare_pair`` then
``regtool.models.inputs.view_inputs``); the ground truth follows ``regtool.losses.targets``:

    T_ref_from_query      (4, 4) float32, = T_ref_m2c @ inv(T_query_m2c)
    T_ref_from_query_sym  (S, 4, 4) float32, the poses equivalent under the object's symmetries
                          (ground truth first; at most ``MAX_SYMMETRY_POSES``, continuous groups
                          subsampled evenly), padded with the ground truth in ``collate_samples``
    visible_c_q, visible_f_q  (N,) bool: the sampled query point's pixel lies in the ground-truth
                          VISIBLE mask of the query object (all True when the pair has none)
    rac_centre (3,), rac_scale ()  RAC normalisation of the unsampled reference cloud
"""
from __future__ import annotations

import numpy as np
import torch

from regtool.losses.ragc import rac_normalisation
from regtool.losses.targets import symmetric_relative_poses, visible_at_pixels
from regtool.models.config import ModelConfig
from regtool.models.inputs import collate, pair_inputs, view_inputs
from regtool.preprocess import prepare_pair

MAX_SYMMETRY_POSES = 24


def limited_symmetries(symmetries: np.ndarray | None, max_count: int = MAX_SYMMETRY_POSES) -> np.ndarray | None:
    """(S, 4, 4) symmetries -> at most ``max_count`` of them, evenly spaced (identity kept first)."""
    if symmetries is None:
        return None
    symmetries = np.asarray(symmetries, dtype=np.float64)
    if len(symmetries) <= max_count:
        return symmetries
    keep = np.unique(np.linspace(0, len(symmetries) - 1, max_count).round().astype(int))
    return symmetries[keep]


def pair_sample(pair, config: ModelConfig, seed: int = 0) -> dict:
    """One Pair -> dict of unbatched tensors (model inputs + ground truth, see module doc).

    Raises ``InputError`` when a view has too few valid points after preprocessing."""
    query_view, ref_view = prepare_pair(pair.query, pair.ref)
    q = view_inputs(query_view, config, seed=seed)
    r = view_inputs(ref_view, config, seed=seed + 2)
    sample = pair_inputs(q, r)
    T_gt = np.asarray(pair.T_ref_m2c, dtype=np.float64) @ np.linalg.inv(np.asarray(pair.T_query_m2c, dtype=np.float64))
    sample["T_ref_from_query"] = torch.tensor(T_gt, dtype=torch.float32)
    sample["T_ref_from_query_sym"] = torch.tensor(
        symmetric_relative_poses(pair.T_ref_m2c, pair.T_query_m2c, limited_symmetries(pair.symmetries)),
        dtype=torch.float32)
    visib = getattr(pair, "query_visib_mask", None)
    for stage in ("c", "f"):
        pixels = query_view.pixels[q[f"idx_{stage}"].numpy()]
        sample[f"visible_{stage}_q"] = torch.from_numpy(visible_at_pixels(pixels, visib))
    centre, scale = rac_normalisation(ref_view.points)
    sample["rac_centre"] = torch.tensor(centre, dtype=torch.float32)
    sample["rac_scale"] = torch.tensor(scale, dtype=torch.float32)
    return sample


def collate_samples(samples: list[dict]) -> dict:
    """Samples -> batch of (B, ...) tensors; symmetry pose sets padded with the ground truth."""
    if "T_ref_from_query_sym" in samples[0]:
        size = max(s["T_ref_from_query_sym"].shape[0] for s in samples)
        padded = []
        for s in samples:
            sym = s["T_ref_from_query_sym"]
            if sym.shape[0] < size:
                sym = torch.cat([sym, sym[:1].expand(size - sym.shape[0], 4, 4)])
            padded.append({**s, "T_ref_from_query_sym": sym})
        samples = padded
    return collate(samples)
