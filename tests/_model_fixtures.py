"""Synthetic pairs for the model tests: an asymmetric cloud seen in two camera frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from regtool.geometry.se3 import make_transform, random_rotation


def asymmetric_cloud(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) metres: points on a bumpy ellipsoid (semi-axes 6, 4, 2.5 cm), no symmetry."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    bump = 1.0 + 0.25 * np.exp(-8 * np.sum((d - [0.6, 0.6, 0.5]) ** 2, axis=1))
    return d * np.array([0.06, 0.04, 0.025]) * bump[:, None]


def synthetic_pair_batch(cfg, seed: int = 0, rot_deg: float = 60.0, token_dim: int = 472,
                         same_samples: bool = False) -> dict:
    """One pair as a model batch (B = 1) with ground truth: random tokens, random crop pixels,
    the same object points in the query camera and (moved by T_ref_from_query) the reference
    camera. Coarse/fine samples are drawn independently per view, or (same_samples) the same
    object points in both views, so that exact correspondences exist."""
    from regtool.losses.ragc import rac_normalisation

    rng = np.random.default_rng(seed)
    obj = asymmetric_cloud(3000, rng)
    T_q = make_transform(random_rotation(rng), [0.02, -0.01, 0.6])
    T_gt = make_transform(random_rotation(rng, rot_deg, rot_deg), [0.05, 0.02, 0.03])
    pts_q = obj @ T_q[:3, :3].T + T_q[:3, 3]
    pts_r = pts_q @ T_gt[:3, :3].T + T_gt[:3, 3]
    centre, scale = rac_normalisation(pts_r)
    batch = {"T_ref_from_query": torch.tensor(T_gt, dtype=torch.float32)[None],
             "rac_centre": torch.tensor(centre, dtype=torch.float32)[None],
             "rac_scale": torch.tensor([scale], dtype=torch.float32)}
    shared = {st: rng.choice(len(obj), n, replace=False) for st, n in (("c", cfg.n_coarse), ("f", cfg.n_fine))}
    for side, pts in (("q", pts_q), ("r", pts_r)):
        batch[f"tokens_{side}"] = torch.randn(1, token_dim, 14, 14, generator=torch.Generator().manual_seed(seed + (side == "r")))
        for stage, n in (("c", cfg.n_coarse), ("f", cfg.n_fine)):
            idx = shared[stage] if same_samples else rng.choice(len(pts), n, replace=False)
            batch[f"pts_{stage}_{side}"] = torch.tensor(pts[idx], dtype=torch.float32)[None]
            batch[f"uv_{stage}_{side}"] = torch.tensor(rng.uniform(0, 224, (n, 2)), dtype=torch.float32)[None]
    return batch


@pytest.fixture
def one_thread():
    """Run a test with one torch thread (the 2-core test machine is shared)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
