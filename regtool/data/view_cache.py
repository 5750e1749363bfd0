"""Render once, pair many: a per-object cache of noise-free views from which pairs are drawn.

Each view is rendered in its own random scene (camera, lights, table, clutter). View k has
rotation delta_k @ R_base with |delta_k| drawn in 10-degree strata over [0, 90], so pairs of every
rotation bin exist; pairwise symmetry-reduced angles are precomputed. Sensor noise and mask
perturbations are NOT cached: they are drawn each time a pair is drawn (pairs.make_pair).
Views are cropped around the target (intrinsics shifted) to keep the cache small.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from regtool.data.asset import MeshAsset
from regtool.data.pairs import asset_symmetries
from regtool.data.views import render_target_view
from regtool.data.render import RenderedView
from regtool.data.scene import SceneConfig
from regtool.data.symmetry import symmetry_reduced_angle_deg
from regtool.geometry import random_rotation

BIN_DEG = 10.0
_FIELDS = ("depth_m", "rgb", "mask_visib", "mask_amodal", "labels")


def crop_view(view: RenderedView, margin: float = 0.6) -> RenderedView:
    """Crop to the target's amodal box enlarged by ``margin`` x its size on each side; K shifted."""
    ys, xs = np.nonzero(view.mask_amodal | view.mask_visib)
    if len(xs) == 0:
        return view
    h, w = view.depth_m.shape
    bw, bh = xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
    x0, x1 = max(0, int(xs.min() - margin * bw)), min(w, int(xs.max() + 1 + margin * bw))
    y0, y1 = max(0, int(ys.min() - margin * bh)), min(h, int(ys.max() + 1 + margin * bh))
    K = view.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    crop = {f: getattr(view, f)[y0:y1, x0:x1].copy() for f in _FIELDS}
    return RenderedView(**crop, visib_fract=view.visib_fract, K=K, T_m2c=view.T_m2c.copy(),
                        meta={**view.meta, "crop_offset": (x0, y0)})


class ObjectViewCache:
    """views: list of RenderedView of one asset; angles (V, V) symmetry-reduced degrees."""

    def __init__(self, asset: MeshAsset, views: list[RenderedView]):
        self.asset = asset
        self.views = views
        self.symmetries = asset_symmetries(asset)
        n = len(views)
        self.angles = np.zeros((n, n))
        for i in range(n):
            for j in range(i + 1, n):
                a = symmetry_reduced_angle_deg(views[i].T_m2c, views[j].T_m2c, self.symmetries)
                self.angles[i, j] = self.angles[j, i] = a
        self._model_points = None

    @property
    def model_points(self) -> np.ndarray:
        if self._model_points is None:
            self._model_points = self.asset.model_points(2000)
        return self._model_points

    @classmethod
    def render(cls, asset: MeshAsset, n_views: int = 18, seed: int = 0, distractor_pool=(),
               scene_cfg: SceneConfig | None = None, min_visib: float = 0.5, min_pixels: int = 300,
               crop_margin: float | None = 0.6) -> "ObjectViewCache":
        rng = np.random.default_rng([int(seed), 4242])
        scene_cfg = scene_cfg or SceneConfig()
        R_base = random_rotation(rng)
        n_bins = 9
        views = []
        for k in range(n_views):
            b = k % n_bins
            delta = np.eye(3) if k == 0 else random_rotation(rng, (b + 1) * BIN_DEG, b * BIN_DEG)
            view = render_target_view(asset, delta @ R_base, rng, list(distractor_pool), scene_cfg,
                                      min_visib, min_pixels)
            views.append(crop_view(view, crop_margin) if crop_margin is not None else view)
        return cls(asset, views)

    def draw(self, rng: np.random.Generator, angle_range=(0.0, 90.0)) -> tuple[int, int, float]:
        """A (query, ref) view-index pair, i != j: a 10-degree bin of angle_range uniformly among
        the non-empty ones, then a pair of that bin uniformly."""
        lo, hi = angle_range
        iu, ju = np.triu_indices(len(self.views), 1)
        ang = self.angles[iu, ju]
        candidates = []
        for b_lo in np.arange(lo, hi, BIN_DEG):
            sel = np.flatnonzero((ang >= b_lo) & (ang <= min(b_lo + BIN_DEG, hi)))
            if len(sel):
                candidates.append(sel)
        if candidates:
            sel = candidates[int(rng.integers(len(candidates)))]
            k = int(sel[rng.integers(len(sel))])
        else:  # no pair in range: the closest one
            k = int(np.argmin(np.minimum(abs(ang - lo), abs(ang - hi))))
        i, j = int(iu[k]), int(ju[k])
        if rng.uniform() < 0.5:
            i, j = j, i
        return i, j, float(self.angles[i, j])

    # ----------------------------------------------------------------- disk io
    def save(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {"K": np.stack([v.K for v in self.views]), "T_m2c": np.stack([v.T_m2c for v in self.views]),
                  "visib_fract": np.array([v.visib_fract for v in self.views])}
        for i, v in enumerate(self.views):
            for f in _FIELDS:
                arrays[f"{f}_{i}"] = getattr(v, f)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike, asset: MeshAsset) -> "ObjectViewCache":
        with np.load(path) as z:
            views = [RenderedView(**{f: z[f"{f}_{i}"] for f in _FIELDS}, visib_fract=float(z["visib_fract"][i]),
                                  K=z["K"][i], T_m2c=z["T_m2c"][i]) for i in range(len(z["K"]))]
        return cls(asset, views)


def write_view_caches(out_dir: str | os.PathLike, split: str = "train", indices=range(100), n_views: int = 18,
                      seed: int = 0, scene_cfg: SceneConfig | None = None, n_distractor_objects: int = 16) -> list[Path]:
    """Cache writer for a fixed object set: one npz per object (skipped when present: resumable)."""
    from tqdm import tqdm

    from regtool.data.pairs import object_pool

    indices = list(indices)
    targets = object_pool(split, indices)
    distractors = object_pool(split, range(max(indices) + 1, max(indices) + 1 + n_distractor_objects),
                              detect_symmetry=False)
    paths = []
    for k in tqdm(range(len(indices)), desc="view caches"):
        path = cache_path(out_dir, targets.indices[k], split, n_views, seed)
        if not path.exists():
            asset = targets[k]
            ObjectViewCache.render(asset, n_views, seed=hash_seed(seed, split, targets.indices[k]),
                                   distractor_pool=distractors, scene_cfg=scene_cfg).save(path)
        paths.append(path)
    return paths


def cache_path(folder, index: int, split: str, n_views: int, seed: int) -> Path:
    return Path(folder) / f"{split}_{index:08d}_v{n_views}_s{seed}.npz"


def hash_seed(seed: int, split: str, index: int) -> int:
    return int(np.random.default_rng([int(seed), 1 if split == "train" else 2, int(index)]).integers(2**62))
