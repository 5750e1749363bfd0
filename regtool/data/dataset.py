"""torch Dataset of rendered pairs, drawn online from per-object view caches.

Item idx of epoch e is a pure function of (seed, e, idx): every DataLoader worker draws different,
reproducible pairs with no shared RNG state (``set_epoch`` changes the draw per epoch). View caches
are rendered on first use in each worker and kept in an LRU; with ``cache_dir`` they are written to
disk once (npz) and loaded from there by every worker and later runs.

Item (numpy; ``collate_pairs`` stacks what has equal shapes and lists the rest):
  query_rgb / ref_rgb (H, W, 3) uint8; query_depth / ref_depth (H, W) float32 metres (0 = missing);
  query_K / ref_K (3, 3); query_mask / ref_mask (H, W) bool (input masks, query perturbed);
  query_visib_mask (H, W) bool (ground-truth visible mask of the query);
  T_query_m2c / T_ref_m2c / T_ref_from_query (4, 4) float64 metres; model_points (M, 3) metres;
  diameter float metres; symmetries (S, 4, 4); rotation_deg float; protocol, obj_id, pair_id str.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from regtool.data.pairs import PROTOCOLS, Pair, get_protocol, make_pair, mesh_file, object_pool
from regtool.data.scene import SceneConfig
from regtool.data.sensor import SensorConfig
from regtool.data.view_cache import ObjectViewCache, cache_path, hash_seed

try:
    import torch
    from torch.utils.data import Dataset
except ImportError:  # pragma: no cover
    torch = None
    Dataset = object


def pair_to_item(pair: Pair) -> dict:
    """Pair -> dict of numpy arrays / scalars (see the module docstring)."""
    item = {"pair_id": pair.pair_id, "obj_id": pair.obj_id, "protocol": pair.protocol,
            "rotation_deg": float(pair.rotation_deg), "diameter": float(pair.diameter),
            "T_query_m2c": pair.T_query_m2c, "T_ref_m2c": pair.T_ref_m2c,
            "T_ref_from_query": pair.T_ref_from_query, "model_points": pair.model_points,
            "symmetries": pair.symmetries, "query_visib_mask": pair.query_visib_mask}
    for side, obs in (("query", pair.query), ("ref", pair.ref)):
        item[f"{side}_rgb"] = obs.rgb
        item[f"{side}_depth"] = obs.depth_m.astype(np.float32)
        item[f"{side}_K"] = obs.K
        item[f"{side}_mask"] = obs.mask
    return item


def collate_pairs(batch: list[dict]) -> dict:
    """Stack equal-shaped arrays into torch tensors; keep lists for strings and ragged arrays."""
    out = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if isinstance(vals[0], np.ndarray) and all(v.shape == vals[0].shape for v in vals):
            out[key] = torch.from_numpy(np.stack(vals))
        elif isinstance(vals[0], float):
            out[key] = torch.tensor(vals)
        else:
            out[key] = vals
    return out


def worker_init_fn(worker_id: int) -> None:
    """Seed numpy's and Python's global RNGs per worker (items themselves use their own RNG)."""
    import random

    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


class RenderedPairDataset(Dataset):
    """Online pairs over ``n_objects`` procedural objects of a split.

    protocols: {name: weight} mixture, e.g. {"view-pairs": 0.5, "mild": 0.2, "challenging": 0.3}.
    """

    def __init__(self, split: str = "train", n_objects: int = 1000, length: int = 10000,
                 protocols: dict | None = None, views_per_object: int = 18, seed: int = 0,
                 cache_dir: str | None = None, scene_cfg: SceneConfig | None = None,
                 sensor_cfg: SensorConfig | None = None, memory_cache: int = 64,
                 n_distractor_objects: int = 32, crop_margin: float | None = 0.6, with_mesh_path: bool = False,
                 extra_assets=None):
        self.split = split
        self.targets = object_pool(split, range(n_objects))
        # extra_assets: e.g. mesh_sources.pybullet_meshes("train"), appended to the targets
        self.extra_assets = list(extra_assets or [])
        self.distractors = object_pool(split, range(n_objects, n_objects + n_distractor_objects), detect_symmetry=False)
        self.length = int(length)
        protocols = protocols or {"view-pairs": 0.6, "mild": 0.2, "challenging": 0.2}
        for name in protocols:
            get_protocol(name)
        self.protocol_names = list(protocols)
        w = np.asarray([protocols[n] for n in self.protocol_names], float)
        self.protocol_p = w / w.sum()
        self.views_per_object = views_per_object
        self.seed = int(seed)
        self.epoch = 0
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.scene_cfg = scene_cfg or SceneConfig()
        self.sensor_cfg = sensor_cfg or SensorConfig()
        self.memory_cache = memory_cache
        self.crop_margin = crop_margin
        self.with_mesh_path = with_mesh_path
        self._caches: OrderedDict[int, ObjectViewCache] = OrderedDict()

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.length

    def view_cache(self, k: int) -> ObjectViewCache:
        """The view cache of target k (memory LRU, then disk, else rendered)."""
        if k in self._caches:
            self._caches.move_to_end(k)
            return self._caches[k]
        if k >= len(self.targets):
            asset = self.extra_assets[k - len(self.targets)]
            index = 90_000_000 + (k - len(self.targets))
        else:
            asset = self.targets[k]
            index = self.targets.indices[k]
        seed = hash_seed(self.seed, self.split, index)
        path = None if self.cache_dir is None else cache_path(self.cache_dir, index, self.split,
                                                              self.views_per_object, self.seed)
        if path is not None and path.exists():
            cache = ObjectViewCache.load(path, asset)
        else:
            cache = ObjectViewCache.render(asset, self.views_per_object, seed, self.distractors,
                                           self.scene_cfg, crop_margin=self.crop_margin)
            if path is not None:
                cache.save(path)
        self._caches[k] = cache
        while len(self._caches) > self.memory_cache:
            self._caches.popitem(last=False)
        return cache

    def get_pair(self, idx: int) -> Pair:
        rng = np.random.default_rng([self.seed, self.epoch, int(idx), 99])
        k = int(rng.integers(len(self.targets) + len(self.extra_assets)))
        proto = PROTOCOLS[self.protocol_names[int(rng.choice(len(self.protocol_names), p=self.protocol_p))]]
        cache = self.view_cache(k)
        i, j, _ = cache.draw(rng, proto.angle_range)
        mesh = mesh_file(cache.asset) if self.with_mesh_path else None
        return make_pair(f"{self.split}_{self.epoch}_{idx}", cache.asset, cache.views[i], cache.views[j], proto,
                         rng, self.sensor_cfg, symmetries=cache.symmetries, mesh_path=mesh,
                         model_points=cache.model_points)

    def __getitem__(self, idx: int) -> dict:
        return pair_to_item(self.get_pair(idx))
