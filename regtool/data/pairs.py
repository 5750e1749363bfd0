"""Pairs of RGB-D views of one object, the evaluation protocols and their samplers.

A Pair holds a query and a reference Observation rendered in DIFFERENT scenes (camera, distance,
lighting, table, clutter), the model-to-camera poses of both (metres) and the ground-truth relative
pose T_ref_from_query = T_ref_m2c @ inv(T_query_m2c), which maps query-camera points into the
reference camera frame.

Protocols (rotation angles are symmetry-reduced geodesic angles of the relative rotation, drawn
uniformly over 10-degree bins):
  "view-pairs":  0-90 deg, ground-truth visible masks
  "challenging": 60-90 deg, clutter touching the target, query mask dilated by a random radius
                 of 0.05-0.25 sqrt(mask area)
  "mild":        0-90 deg, query mask with segmenter-like noise
  "first-frame": one fixed reference view per object, queries 0-90 deg from it
  "real-like":   0-90 deg, the query through SensorConfig.real_like() (correlated z^2 noise,
                 edge bands, projector shadows, texture holes, disparity steps, 1-2 px
                 depth-to-RGB misregistration) with its mask bleeding 1-3 px onto the background;
                 the reference through the default sensor (a rendered reference, as in practice)
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from regtool.data.asset import MeshAsset
from regtool.data.pair_types import (  # noqa: F401  (re-exported: the pair API lives here)
    _PROTOCOL_CODES, BIN_DEG, PROTOCOLS, Pair, Protocol, get_protocol, mesh_file)
from regtool.data.masks import challenging_dilation, dilate, mild_mask_noise
from regtool.data.render import RenderedView
from regtool.data.scene import SceneConfig
from regtool.data.sensor import SensorConfig
from regtool.data.views import observe, render_target_view  # noqa: F401  (re-exported)
from regtool.data.symmetry import symmetry_reduced_angle_deg, symmetry_transforms
from regtool.errors import InputError
from regtool.geometry import random_rotation


# ----------------------------------------------------------------------- rotations
def asset_symmetries(asset: MeshAsset) -> np.ndarray:
    """(S, 4, 4) symmetry transforms of an asset (identity first), metres."""
    return symmetry_transforms(asset.symmetries_discrete, asset.symmetries_continuous)


def sample_rotation_pair(rng: np.random.Generator, symmetries: np.ndarray,
                         angle_range=(0.0, 90.0), R_fixed: np.ndarray | None = None,
                         max_tries: int = 200) -> tuple[np.ndarray, np.ndarray, float]:
    """-> (R_a, R_b, symmetry-reduced angle in degrees). A 10-degree bin inside angle_range is
    drawn uniformly, then a relative rotation R_b R_a^T whose reduced angle falls in that bin.
    R_fixed: use it as R_a (first-frame reference)."""
    lo, hi = angle_range
    edges = np.arange(lo, hi, BIN_DEG)
    b_lo = float(rng.choice(edges))
    b_hi = min(b_lo + BIN_DEG, hi)
    R_a = random_rotation(rng) if R_fixed is None else R_fixed
    best = None
    for _ in range(max_tries):
        delta = random_rotation(rng, max_angle_deg=b_hi, min_angle_deg=b_lo)
        R_b = delta @ R_a
        T_a, T_b = np.eye(4), np.eye(4)
        T_a[:3, :3], T_b[:3, :3] = R_a, R_b
        ang = symmetry_reduced_angle_deg(T_a, T_b, symmetries)
        if b_lo <= ang <= b_hi:
            return R_a, R_b, ang
        gap = min(abs(ang - b_lo), abs(ang - b_hi))
        if best is None or gap < best[0]:
            best = (gap, R_b, ang)
    return R_a, best[1], best[2]


# --------------------------------------------------------------------------- views
def perturb_query_mask(mask_visib: np.ndarray, protocol: Protocol, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    if protocol.query_mask == "dilate":
        mask, radius = challenging_dilation(mask_visib, rng, protocol.dilation_fraction)
        return mask, {"dilation_radius_px": radius}
    if protocol.query_mask == "mild":
        return mild_mask_noise(mask_visib, rng), {}
    if protocol.query_mask == "bleed":
        radius = int(rng.integers(protocol.bleed_px[0], protocol.bleed_px[1] + 1))
        return dilate(mask_visib, radius), {"bleed_px": radius}
    return mask_visib.copy(), {}


def query_sensor(protocol: Protocol, sensor_cfg: SensorConfig) -> SensorConfig:
    """The query's sensor: SensorConfig.real_like() for a real-like protocol, else ``sensor_cfg``."""
    if protocol.query_sensor == "real-like":
        return SensorConfig.real_like()
    return sensor_cfg


def make_pair(pair_id: str, asset: MeshAsset, q_view: RenderedView, r_view: RenderedView,
              protocol: Protocol, rng: np.random.Generator, sensor_cfg: SensorConfig,
              symmetries: np.ndarray | None = None, mesh_path: str | None = None,
              model_points: np.ndarray | None = None, ref_rng: np.random.Generator | None = None) -> Pair:
    """Pair from two noise-free views: query mask perturbed per protocol, sensor effects drawn now
    (the reference's from ``ref_rng`` when given, so a fixed reference stays identical)."""
    symmetries = asset_symmetries(asset) if symmetries is None else symmetries
    q_mask, meta = perturb_query_mask(q_view.mask_visib, protocol, rng)
    query = observe(q_view, rng, query_sensor(protocol, sensor_cfg), q_mask)
    ref = observe(r_view, rng if ref_rng is None else ref_rng, sensor_cfg, r_view.mask_visib)
    meta.update(query_visib_fract=q_view.visib_fract, ref_visib_fract=r_view.visib_fract,
                query_mask_amodal=q_view.mask_amodal, ref_mask_amodal=r_view.mask_amodal)
    return Pair(pair_id=pair_id, query=query, ref=ref, T_query_m2c=q_view.T_m2c.copy(),
                T_ref_m2c=r_view.T_m2c.copy(), obj_id=asset.obj_id,
                model_points=asset.model_points(2000) if model_points is None else model_points,
                diameter=asset.diameter, symmetries=symmetries, mesh_path=mesh_path,
                protocol=protocol.name,
                rotation_deg=symmetry_reduced_angle_deg(q_view.T_m2c, r_view.T_m2c, symmetries),
                query_visib_mask=q_view.mask_visib.copy(), meta=meta)


# ------------------------------------------------------------------------ samplers
class ObjectPool(Sequence):
    """Procedural objects of a split ("train" / "val") by index, built lazily on first access."""

    def __init__(self, split: str, indices, detect_symmetry: bool = True):
        self.split = split
        self.indices = [int(i) for i in indices]
        self.detect_symmetry = detect_symmetry

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k):
        from regtool.data.objects import cached_procedural_object, object_seed

        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        return cached_procedural_object(object_seed(self.split, self.indices[k]), self.detect_symmetry)


def object_pool(split: str, indices, detect_symmetry: bool = True) -> ObjectPool:
    """Procedural objects of a split ("train" / "val") by index (lazy, memoised). Distractor pools
    skip the symmetry detection (detect_symmetry=False)."""
    return ObjectPool(split, indices, detect_symmetry)


def _protocol_code(name: str) -> int:
    return _PROTOCOL_CODES[name]


def render_pair(index: int, protocol: str | Protocol, targets: list[MeshAsset],
                distractors: list[MeshAsset], seed: int = 0, scene_cfg: SceneConfig | None = None,
                sensor_cfg: SensorConfig | None = None, min_visib: float = 0.5,
                min_pixels: int = 300, write_meshes: bool = True) -> Pair:
    """The index-th pair of a protocol: deterministic in (seed, protocol, index) alone, so a set
    can be rendered in any order, in parallel or resumed."""
    proto = get_protocol(protocol) if isinstance(protocol, str) else protocol
    ref_rng = None
    asset = targets[index % len(targets)]
    scene_cfg = scene_cfg or SceneConfig()
    scene_cfg = SceneConfig(**{**scene_cfg.__dict__, "n_distractors": proto.n_distractors,
                               "touching_prob": proto.touching_prob})
    sensor_cfg = sensor_cfg or SensorConfig()
    syms = asset_symmetries(asset)
    rng = np.random.default_rng([int(seed), _protocol_code(proto.name), int(index)])
    if proto.fixed_reference:
        ref_rng = np.random.default_rng([int(seed), _protocol_code(proto.name), 1_000_000 + index % len(targets)])
        R_ref = random_rotation(ref_rng)
        r_view = render_target_view(asset, R_ref, ref_rng, distractors, scene_cfg, min_visib, min_pixels)
        _, R_q, _ = sample_rotation_pair(rng, syms, proto.angle_range, R_fixed=R_ref)
    else:
        R_q, R_ref, _ = sample_rotation_pair(rng, syms, proto.angle_range)
        r_view = render_target_view(asset, R_ref, rng, distractors, scene_cfg, min_visib, min_pixels)
    q_view = render_target_view(asset, R_q, rng, distractors, scene_cfg, min_visib, min_pixels)
    return make_pair(f"{proto.name}_{seed}_{index:06d}", asset, q_view, r_view, proto, rng, sensor_cfg,
                     symmetries=syms, mesh_path=mesh_file(asset) if write_meshes else None, ref_rng=ref_rng)


def generate_pairs(protocol: str, n_pairs: int, seed: int = 0, split: str = "val", n_objects: int = 10,
                   n_distractor_objects: int = 8, progress: bool = False, **kwargs) -> list[Pair]:
    """n_pairs pairs of a protocol over the first n_objects objects of a split; distractors are other
    objects of the same split (validation data never uses training objects)."""
    get_protocol(protocol)
    targets = object_pool(split, range(n_objects))
    distractors = object_pool(split, range(n_objects, n_objects + n_distractor_objects), detect_symmetry=False)
    it = range(n_pairs)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"render {protocol}")
    return [render_pair(i, protocol, targets, distractors, seed, **kwargs) for i in it]


def load_pairs(source: str | os.PathLike, n_pairs: int | None = None, seed: int = 0) -> list[Pair]:
    """Pairs from a directory written by ``regtool render`` (BOP scenes + pairs.json), from a real
    frame folder with a ``scene.json`` (with meshes: ``regtool.data.real_query``, 12 pairs per
    object; without: ``regtool.data.real``, default 12 pairs), from a real-reference pair list
    (``regtool.data.real_pairs``: a pairs.json naming real frame folders), or rendered on
    the fly from the VALIDATION objects for a protocol name (default 20 pairs)."""
    if isinstance(source, str) and source in PROTOCOLS:
        return generate_pairs(source, 20 if n_pairs is None else int(n_pairs), seed=seed)
    path = Path(source)
    if not path.exists():
        raise InputError(f"source: {source!r} is neither a protocol name ({sorted(PROTOCOLS)}) "
                         "nor an existing directory")
    if (path / "scene.json").exists() and not (path / "pairs.json").exists():
        from regtool.data.real_query import has_meshes, real_query_pairs

        if has_meshes(path):     # one real frame with meshes: real queries against rendered references
            return real_query_pairs(path, n_pairs=n_pairs, seed=seed)
        from regtool.data.real import real_frame_pairs    # without: the real view against itself

        return real_frame_pairs(path, n_pairs=12 if n_pairs is None else int(n_pairs), seed=seed)
    from regtool.data.real_pairs import is_real_pair_list, real_reference_pairs

    if is_real_pair_list(path):      # real query against real reference, views named by frame folder
        return real_reference_pairs(path, n_pairs=n_pairs)
    if not (path / "pairs.json").exists():
        raise InputError(f"source: {path} has no pairs.json; render one with `regtool render --out {path}` "
                         "or, for a real BOP dataset, build a pair list with regtool.data.bop.bop_protocol_pairs "
                         "and read it with regtool.data.bop.read_pair_set(root, pair_list=...)")
    from regtool.data.bop import read_pair_set

    return read_pair_set(path, n_pairs=n_pairs)
