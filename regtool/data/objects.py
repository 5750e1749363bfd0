"""Procedural objects: unions of primitives with procedural UV textures, 3-30 cm, from a seed.

Splits by seed range: training objects use seeds [0, VALIDATION_SEED_OFFSET), validation objects
seeds VALIDATION_SEED_OFFSET + i; training never draws a validation seed.
About a third of the objects are built coaxially from solids of revolution with symmetry-keeping
textures, so the data holds symmetric objects; their symmetry group is detected and stored.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from regtool.data import primitives as prim
from regtool.data.asset import MeshAsset
from regtool.data.symmetry import detect_symmetries
from regtool.data.textures import SYMMETRY_PRESERVING_KINDS, make_texture, texture_atlas

VALIDATION_SEED_OFFSET = 10_000_000
MIN_SIZE_M, MAX_SIZE_M = 0.03, 0.30
TILE = 128

REVOLUTION_KINDS = ("cylinder", "cone", "frustum", "ellipsoid", "torus")
ALL_KINDS = REVOLUTION_KINDS + ("box", "superquadric", "extrusion")


def object_seed(split: str, index: int) -> int:
    """Seed of the index-th object of split "train" or "val"."""
    if split == "train":
        if not 0 <= index < VALIDATION_SEED_OFFSET:
            raise ValueError(f"index: training objects have indices in [0, {VALIDATION_SEED_OFFSET}), got {index}")
        return int(index)
    if split in ("val", "validation"):
        return VALIDATION_SEED_OFFSET + int(index)
    raise ValueError(f"split: expected 'train' or 'val', got {split!r}")


def is_validation_seed(seed: int) -> bool:
    return seed >= VALIDATION_SEED_OFFSET


def _random_part(rng: np.random.Generator, kind: str) -> prim.Part:
    """A primitive of size about 1 (unit-ish extents)."""
    r = rng.uniform(0.25, 0.6)
    h = rng.uniform(0.3, 1.2)
    if kind == "cylinder":
        return prim.cylinder(r, h)
    if kind == "cone":
        return prim.cone(r, h)
    if kind == "frustum":
        return prim.frustum(r, r * rng.uniform(0.3, 0.9), h)
    if kind == "ellipsoid":
        return prim.superquadric(r, r, rng.uniform(0.3, 0.7) * (1 if rng.uniform() < 0.5 else 1.6))
    if kind == "torus":
        return prim.torus(r, r * rng.uniform(0.15, 0.45))
    if kind == "box":
        return prim.box(*rng.uniform(0.3, 1.0, 3))
    if kind == "superquadric":
        a, b, c = rng.uniform(0.25, 0.55, 3)
        return prim.superquadric(a, b, c, rng.uniform(0.2, 1.5), rng.uniform(0.2, 1.5))
    if kind == "extrusion":
        if rng.uniform() < 0.5:
            profile = prim.polygon_profile(int(rng.choice([3, 4, 5, 6, 8])))
        else:
            profile = prim.harmonic_profile(rng)
        return prim.extrusion(r, h, profile)
    raise ValueError(kind)


def _random_rotation(rng) -> np.ndarray:
    T = np.eye(4)
    if rng.uniform() < 0.5:  # axis-aligned: a random 90-degree orientation
        T[:3, :3] = Rotation.from_euler("xyz", rng.integers(0, 4, 3) * 90, degrees=True).as_matrix()
    else:
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    return T


def _coaxial_stack(rng, n_parts) -> list[prim.Part]:
    parts, top = [], 0.0
    for i in range(n_parts):
        p = _random_part(rng, str(rng.choice(REVOLUTION_KINDS)))
        zmin, zmax = p.vertices[:, 2].min(), p.vertices[:, 2].max()
        overlap = 0.1 * (zmax - zmin) if i else 0.0
        T = np.eye(4)
        T[2, 3] = top - zmin - overlap
        if rng.uniform() < 0.3:  # upside down
            T[:3, :3] = np.diag([1.0, -1.0, -1.0])
            T[2, 3] = top + zmax - overlap
        p = p.transformed(T)
        top = p.vertices[:, 2].max()
        parts.append(p)
    return parts


def _attached(rng, n_parts) -> list[prim.Part]:
    main = _random_part(rng, str(rng.choice(ALL_KINDS)))
    parts = [main]
    lo, hi = main.vertices.min(0), main.vertices.max(0)
    for _ in range(n_parts - 1):
        p = _random_part(rng, str(rng.choice(ALL_KINDS)))
        p = p.transformed(_random_rotation(rng))
        scale = rng.uniform(0.3, 0.8)
        p = prim.Part(p.vertices * scale, p.triangles, p.uvs)
        axis = int(rng.integers(0, 3))
        sign = rng.choice([-1.0, 1.0])
        pos = lo + rng.uniform(0.2, 0.8, 3) * (hi - lo)
        half = (p.vertices.max(0) - p.vertices.min(0)) / 2
        pos[axis] = (hi[axis] if sign > 0 else lo[axis]) + sign * 0.4 * half[axis]
        T = np.eye(4)
        T[:3, 3] = pos - (p.vertices.max(0) + p.vertices.min(0)) / 2
        parts.append(p.transformed(T))
    return parts


def procedural_object(seed: int, detect_symmetry: bool = True) -> MeshAsset:
    """A deterministic procedural MeshAsset (metres, centred at its box centre) from ``seed``."""
    rng = np.random.default_rng([int(seed), 7919])
    n_parts = int(rng.choice([1, 2, 3], p=[0.35, 0.4, 0.25]))
    symmetric_build = rng.uniform() < 0.35
    if symmetric_build:
        parts = _coaxial_stack(rng, n_parts)
        kinds = [str(rng.choice(SYMMETRY_PRESERVING_KINDS)) if rng.uniform() < 0.6 else None
                 for _ in parts]
    else:
        parts = _attached(rng, n_parts)
        kinds = [None] * len(parts)
    tiles = [make_texture(rng, k, TILE) for k in kinds]
    n = len(parts)
    tri_uvs = []
    for i, p in enumerate(parts):
        uv = p.uvs.copy()
        uv[:, 0] = (i + np.clip(uv[:, 0], 0.004, 0.996)) / n
        tri_uvs.append(uv[p.triangles])
    mesh = prim.merge(parts)
    verts = mesh.vertices
    verts = verts - (verts.max(0) + verts.min(0)) / 2
    size = float(np.exp(rng.uniform(np.log(MIN_SIZE_M), np.log(MAX_SIZE_M))))
    verts = verts * (size / (verts.max(0) - verts.min(0)).max())
    asset = MeshAsset(obj_id=f"proc_{int(seed):08d}", vertices=verts, triangles=mesh.triangles,
                      mode="texture", triangle_uvs=np.concatenate(tri_uvs).astype(np.float32),
                      texture=texture_atlas(tiles), source="procedural",
                      meta={"seed": int(seed), "symmetric_build": bool(symmetric_build),
                            "split": "val" if is_validation_seed(seed) else "train"})
    if detect_symmetry:
        asset.symmetries_discrete, asset.symmetries_continuous = detect_symmetries(asset)
    return asset


@lru_cache(maxsize=256)
def cached_procedural_object(seed: int, detect_symmetry: bool = True) -> MeshAsset:
    """procedural_object(seed) memoised per process (treat the result as read-only)."""
    return procedural_object(seed, detect_symmetry)
