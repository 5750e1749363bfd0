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
  "real-reference": 0-180 deg, BOTH views through SensorConfig.real_capture() (real-like plus a
                 per-capture depth offset, scale error and smooth distortion) with masks bleeding
                 1-3 px, as two real captures are; half the pairs (alternating over the indices,
                 pair.meta["turn"]) a random-axis turn, half an object resting on the table on a
                 stable face in both views, turned about the table's normal between the captures,
                 each camera at its own elevation (meta "up_model", "query_table_normal",
                 "ref_table_normal")
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from regtool.data.asset import MeshAsset
from regtool.data.pair_types import (  # noqa: F401  (re-exported: the pair API lives here)
    _PROTOCOL_CODES, BIN_DEG, MASK_KINDS, PROTOCOLS, SENSOR_KINDS, TURN_KINDS, Pair, Protocol, get_protocol,
    mesh_file)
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


def frame_with_z(n: np.ndarray) -> np.ndarray:
    """(3,) unit vector -> a (3, 3) rotation whose third column is n."""
    n = np.asarray(n, np.float64) / np.linalg.norm(n)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(n, x), n], axis=1)


_RESTING_CACHE: dict = {}


def resting_up_axes(asset: MeshAsset) -> tuple[np.ndarray, np.ndarray]:
    """The asset's stable resting faces -> (up axes (F, 3) unit, model frame; probabilities (F,)).

    A face is a plane of the convex hull (coplanar hull triangles merged) over which the hull's
    volume centroid projects inside the face; its up axis is minus its outward normal (what
    points away from the table when the object lies on it) and its probability is proportional
    to its area. Without a stable face (a degenerate hull) every face counts. Memoised per
    vertex array."""
    import zlib

    key = (asset.obj_id, zlib.crc32(np.ascontiguousarray(asset.vertices).tobytes()), len(asset.vertices))
    if key not in _RESTING_CACHE:
        if len(_RESTING_CACHE) > 256:
            _RESTING_CACHE.clear()
        _RESTING_CACHE[key] = _resting_up_axes(asset)
    return _RESTING_CACHE[key]


def _resting_up_axes(asset: MeshAsset) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial import ConvexHull

    pts = asset.vertices[asset.hull_vertex_ids]
    hull = ConvexHull(pts)
    tri = pts[hull.simplices]                                     # (T, 3, 3)
    inner = pts.mean(axis=0)
    vols = np.abs(np.einsum("ij,ij->i", tri[:, 0] - inner, np.cross(tri[:, 1] - inner, tri[:, 2] - inner))) / 6
    centroid = ((tri.sum(axis=1) + inner) / 4 * vols[:, None]).sum(axis=0) / max(vols.sum(), 1e-18)
    normals = hull.equations[:, :3]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keys = np.round(hull.equations / np.array([0.02, 0.02, 0.02, 0.002 * asset.diameter])).astype(np.int64)
    _, face = np.unique(keys, axis=0, return_inverse=True)
    face = face.reshape(-1)
    ups, weights = [], []
    for f in range(face.max() + 1):
        ids = np.flatnonzero(face == f)
        n = normals[ids].sum(axis=0)
        n /= np.linalg.norm(n)
        c = centroid - n * ((centroid - tri[ids, 0]) @ n).mean()    # the centroid projected on the face
        stable = False
        for a, b, cc in tri[ids]:                                   # inside one of its triangles?
            m = np.stack([b - a, cc - a], axis=1)
            uv = np.linalg.lstsq(m, c - a, rcond=None)[0]
            if uv.min() >= -1e-6 and uv.sum() <= 1 + 1e-6:
                stable = True
                break
        ups.append(-n)
        weights.append(areas[ids].sum() * (1.0 if stable else 0.0))
    ups, weights = np.array(ups), np.array(weights)
    if weights.sum() <= 0:
        weights = np.array([areas[face == f].sum() for f in range(face.max() + 1)])
    return ups, weights / weights.sum()


def _reduced_angles_deg(R_a: np.ndarray, R_bs: np.ndarray, symmetries: np.ndarray) -> np.ndarray:
    """symmetry_reduced_angle_deg of R_a against each of R_bs (K, 3, 3) -> (K,) degrees."""
    M = np.einsum("ji,kjl->kil", R_a, R_bs)              # R_a^T R_b
    tr = np.einsum("kij,sij->ks", M, np.asarray(symmetries)[:, :3, :3])
    return np.degrees(np.arccos(np.clip((tr.max(axis=1) - 1) / 2, -1, 1)))


def sample_resting_pair(rng: np.random.Generator, asset: MeshAsset, symmetries: np.ndarray,
                        scene_cfg: SceneConfig, angle_range=(0.0, 180.0), max_tries: int = 40,
                        n_yaw: int = 72) -> dict:
    """Two captures of an object resting on a table: one stable face down in both views (the
    same model-frame up axis), turned about the table's normal between the captures, each
    camera at its own elevation (``sample_table_normal``). A 10-degree bin inside angle_range is
    drawn uniformly (as ``sample_rotation_pair`` does), then faces, table normals and the first
    yaw are drawn until a second yaw puts the symmetry-reduced relative angle in that bin (the
    closest one after max_tries).

    -> {"R_a", "R_b": (3, 3) model-to-camera rotations; "n_a", "n_b": (3,) unit table normals
    in each camera frame (pointing up); "up": (3,) unit up axis, model frame; "angle": degrees},
    with R_a^T n_a = R_b^T n_b = up."""
    from regtool.data.scene import sample_table_normal

    lo, hi = angle_range
    edges = np.arange(lo, hi, BIN_DEG)
    b_lo = float(rng.choice(edges))
    b_hi = min(b_lo + BIN_DEG, hi)
    ups, p = resting_up_axes(asset)
    best = None
    for _ in range(max_tries):
        up = ups[int(rng.choice(len(ups), p=p))]
        n_a, n_b = sample_table_normal(rng, scene_cfg), sample_table_normal(rng, scene_cfg)
        R_table_from_model = frame_with_z(up).T                   # up -> +z of the table frame
        yaw_a = rng.uniform(0, 2 * np.pi)
        yaws = yaw_a + (np.arange(n_yaw) + rng.uniform()) * (2 * np.pi / n_yaw)
        Rz = Rotation.from_rotvec(np.outer(np.r_[yaw_a, yaws], [0, 0, 1.0])).as_matrix()
        R_a = frame_with_z(n_a) @ Rz[0] @ R_table_from_model
        R_bs = frame_with_z(n_b) @ Rz[1:] @ R_table_from_model
        angles = _reduced_angles_deg(R_a, R_bs, symmetries)
        inside = np.flatnonzero((angles >= b_lo) & (angles <= b_hi))
        if len(inside):
            k = int(inside[int(rng.integers(len(inside)))])
            return {"R_a": R_a, "R_b": R_bs[k], "n_a": n_a, "n_b": n_b, "up": up, "angle": float(angles[k])}
        gap = np.minimum(np.abs(angles - b_lo), np.abs(angles - b_hi))
        k = int(np.argmin(gap))
        if best is None or gap[k] < best[0]:
            best = (gap[k], {"R_a": R_a, "R_b": R_bs[k], "n_a": n_a, "n_b": n_b, "up": up, "angle": float(angles[k])})
    return best[1]


def turn_kind(protocol: Protocol, index: int, n_targets: int) -> str:
    """"random" or "resting": the protocol's turn, a "mixed" one alternating over the indices so
    that every object gets both kinds in equal share (index // n_targets + index % n_targets even:
    random)."""
    if protocol.turn != "mixed":
        return protocol.turn
    return "resting" if (index // max(n_targets, 1) + index % max(n_targets, 1)) % 2 else "random"


# --------------------------------------------------------------------------- views
def perturb_mask(mask_visib: np.ndarray, kind: str, protocol: Protocol,
                 rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """(H, W) bool visible mask -> (the mask a view is given (H, W) bool, meta): kind "gt" (a copy),
    "dilate" (radius protocol.dilation_fraction x sqrt(area)), "mild" (segmenter-like noise) or
    "bleed" (dilated by protocol.bleed_px pixels, as a mask drawn on a misregistered colour image)."""
    if kind == "dilate":
        mask, radius = challenging_dilation(mask_visib, rng, protocol.dilation_fraction)
        return mask, {"dilation_radius_px": radius}
    if kind == "mild":
        return mild_mask_noise(mask_visib, rng), {}
    if kind == "bleed":
        radius = int(rng.integers(protocol.bleed_px[0], protocol.bleed_px[1] + 1))
        return dilate(mask_visib, radius), {"bleed_px": radius}
    if kind != "gt":
        raise InputError(f"protocol {protocol.name!r}: mask kind expected one of {MASK_KINDS}, got {kind!r}")
    return mask_visib.copy(), {}


def perturb_query_mask(mask_visib: np.ndarray, protocol: Protocol, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """The query's mask under protocol.query_mask (``perturb_mask``)."""
    return perturb_mask(mask_visib, protocol.query_mask, protocol, rng)


def protocol_sensor(kind: str, sensor_cfg: SensorConfig) -> SensorConfig:
    """A Protocol sensor kind -> SensorConfig: "default" is the caller's ``sensor_cfg``."""
    if kind == "real-like":
        return SensorConfig.real_like()
    if kind == "real-capture":
        return SensorConfig.real_capture()
    if kind != "default":
        raise InputError(f"protocol sensor: expected one of {SENSOR_KINDS}, got {kind!r}")
    return sensor_cfg


def query_sensor(protocol: Protocol, sensor_cfg: SensorConfig) -> SensorConfig:
    """The query's sensor: SensorConfig.real_like() for a real-like protocol, else ``sensor_cfg``."""
    return protocol_sensor(protocol.query_sensor, sensor_cfg)


def ref_sensor(protocol: Protocol, sensor_cfg: SensorConfig) -> SensorConfig:
    """The reference's sensor (protocol.ref_sensor; "default": ``sensor_cfg``)."""
    return protocol_sensor(protocol.ref_sensor, sensor_cfg)


def make_pair(pair_id: str, asset: MeshAsset, q_view: RenderedView, r_view: RenderedView,
              protocol: Protocol, rng: np.random.Generator, sensor_cfg: SensorConfig,
              symmetries: np.ndarray | None = None, mesh_path: str | None = None,
              model_points: np.ndarray | None = None, ref_rng: np.random.Generator | None = None) -> Pair:
    """Pair from two noise-free views: query mask perturbed per protocol, sensor effects drawn now
    (the reference's from ``ref_rng`` when given, so a fixed reference stays identical)."""
    symmetries = asset_symmetries(asset) if symmetries is None else symmetries
    q_mask, meta = perturb_query_mask(q_view.mask_visib, protocol, rng)
    query = observe(q_view, rng, query_sensor(protocol, sensor_cfg), q_mask)
    r_rng = rng if ref_rng is None else ref_rng
    r_mask, r_meta = perturb_mask(r_view.mask_visib, protocol.ref_mask, protocol, r_rng)  # "gt": draws nothing
    meta.update({f"ref_{k}": v for k, v in r_meta.items()})
    ref = observe(r_view, r_rng, ref_sensor(protocol, sensor_cfg), r_mask)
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
    turn = turn_kind(proto, index, len(targets))
    turn_meta = {}
    if turn == "resting":
        if proto.fixed_reference:
            raise InputError(f"protocol {proto.name!r}: resting turns need a reference of their own (fixed_reference)")
        rest = sample_resting_pair(rng, asset, syms, scene_cfg, proto.angle_range)
        r_view = render_target_view(asset, rest["R_b"], rng, distractors, scene_cfg, min_visib, min_pixels,
                                    table_normal=rest["n_b"])
        q_view = render_target_view(asset, rest["R_a"], rng, distractors, scene_cfg, min_visib, min_pixels,
                                    table_normal=rest["n_a"])
        turn_meta = {"up_model": [float(x) for x in rest["up"]],
                     "query_table_normal": [float(x) for x in rest["n_a"]],
                     "ref_table_normal": [float(x) for x in rest["n_b"]]}
    elif proto.fixed_reference:
        ref_rng = np.random.default_rng([int(seed), _protocol_code(proto.name), 1_000_000 + index % len(targets)])
        R_ref = random_rotation(ref_rng)
        r_view = render_target_view(asset, R_ref, ref_rng, distractors, scene_cfg, min_visib, min_pixels)
        _, R_q, _ = sample_rotation_pair(rng, syms, proto.angle_range, R_fixed=R_ref)
    else:
        R_q, R_ref, _ = sample_rotation_pair(rng, syms, proto.angle_range)
        r_view = render_target_view(asset, R_ref, rng, distractors, scene_cfg, min_visib, min_pixels)
    if turn != "resting":
        q_view = render_target_view(asset, R_q, rng, distractors, scene_cfg, min_visib, min_pixels)
    pair = make_pair(f"{proto.name}_{seed}_{index:06d}", asset, q_view, r_view, proto, rng, sensor_cfg,
                     symmetries=syms, mesh_path=mesh_file(asset) if write_meshes else None, ref_rng=ref_rng)
    if proto.turn != "random":   # the protocols of random turns only keep their meta as it was
        pair.meta.update(turn=turn, **turn_meta)
    return pair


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
