"""Object symmetries: numeric detection on a MeshAsset, BOP-style expansion, symmetry-reduced angles.

BOP representation (models_info.json), metres here (mm in the files):
  symmetries_discrete:   list of (4, 4) model-frame transforms, identity excluded
  symmetries_continuous: list of {"axis": (3,), "offset": (3,)} (rotation about axis through offset)
A candidate transform S is a symmetry when every surface point p maps onto the surface (exact
point-to-mesh distance <= ``geom_tol`` x diameter) and, when ``use_color``, the albedo at S(p)
equals the albedo at p: a texture that breaks the symmetry makes it not one.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from regtool._o3d import o3d
from regtool.data.asset import MeshAsset

CONTINUOUS_TEST_DEG = (23.0, 67.0, 131.0, 197.0)
DISCRETE_ORDERS = (2, 3, 4, 5, 6, 8)
PROBE_POINTS = (24, 200)      # nested rejection probes before the full test (points)


def rotation_about(axis: np.ndarray, angle_rad: float, center: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by angle about the line through ``center`` along ``axis``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    R = np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K)   # Rodrigues
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center - R @ center
    return T


def surface_centroid(asset: MeshAsset) -> np.ndarray:
    """(3,) area-weighted centroid of the surface (every symmetry fixes it)."""
    v, f = asset.vertices, asset.triangles
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    return (area[:, None] * v[f].mean(1)).sum(0) / area.sum()


def _candidate_axes(asset: MeshAsset, pts: np.ndarray, center: np.ndarray) -> list[np.ndarray]:
    axes = list(np.eye(3))
    _, vecs = np.linalg.eigh(np.cov((pts - center).T))
    axes += list(vecs.T)
    axes += [np.array(d) / np.sqrt(3) for d in ((1, 1, 1), (1, 1, -1), (1, -1, 1), (-1, 1, 1))]
    axes += [np.array(d) / np.sqrt(2) for d in ((1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1))]
    out = []
    for a in axes:
        if all(abs(a @ b) < 0.999 for b in out):
            out.append(a / np.linalg.norm(a))
    return out


class _SymmetryTester:
    def __init__(self, asset: MeshAsset, n_points: int, use_color: bool, geom_tol: float,
                 color_tol: float, seed: int):
        self.asset = asset
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(asset.vertices.astype(np.float32)),
                                 o3d.core.Tensor(asset.triangles.astype(np.uint32)))
        rng = np.random.default_rng(seed)
        self.use_color = use_color and asset.mode != "constant"
        if self.use_color:
            self.pts, self.cols = asset.sample_surface(n_points, rng, with_color=True)
        else:
            self.pts = asset.sample_surface(n_points, rng)
        self.tol = geom_tol * asset.diameter
        self.color_tol = color_tol

    def is_symmetry(self, T: np.ndarray) -> bool:
        # cheap rejection on a few points first: most candidates are not symmetries. The probes
        # are nested prefixes of the sample, so a smaller probe rejects only what a larger would.
        for n in PROBE_POINTS:
            probe = (self.pts[:n] @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
            if self.scene.compute_distance(o3d.core.Tensor(probe)).numpy().max() > 3 * self.tol:
                return False
        moved = (self.pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        q = o3d.core.Tensor(moved)
        dist = self.scene.compute_distance(q).numpy()
        if np.quantile(dist, 0.995) > self.tol:
            return False
        if not self.use_color:
            return True
        closest = self.scene.compute_closest_points(q)
        tri = closest["primitive_ids"].numpy().astype(np.int64)
        bary = closest["primitive_uvs"].numpy().astype(np.float64)
        cols = self.asset.albedo(tri, bary, closest["points"].numpy().astype(np.float64),
                                 self.asset.vertex_normals[self.asset.triangles[tri]].mean(1))
        diff = np.abs(cols - self.cols).max(1)
        return bool(np.quantile(diff, 0.95) < self.color_tol and diff.mean() < self.color_tol / 3)


def _same(A, B, tol_r=1e-3, tol_t=1e-6):
    return np.abs(A[:3, :3] - B[:3, :3]).max() < tol_r and np.abs(A[:3, 3] - B[:3, 3]).max() < tol_t


def _close_group(gens: list[np.ndarray], scale: float, max_size: int = 48) -> list[np.ndarray]:
    group = [np.eye(4)]
    frontier = list(gens)
    while frontier and len(group) < max_size:
        g = frontier.pop()
        if any(_same(g, h, tol_t=1e-4 * scale) for h in group):
            continue
        group.append(g)
        frontier += [g @ h for h in group] + [h @ g for h in group]
    return group


def detect_symmetries(asset: MeshAsset, use_color: bool = True, n_points: int = 3000,
                      geom_tol: float = 0.004, color_tol: float = 0.12, seed: int = 0):
    """-> (symmetries_discrete: list of (4, 4) metres (identity excluded),
           symmetries_continuous: list of {"axis", "offset"} (at most one axis))."""
    tester = _SymmetryTester(asset, n_points, use_color, geom_tol, color_tol, seed)
    center = surface_centroid(asset)
    axes = _candidate_axes(asset, tester.pts, center)
    continuous = None
    for a in axes:
        if all(tester.is_symmetry(rotation_about(a, np.radians(d), center)) for d in CONTINUOUS_TEST_DEG):
            continuous = a
            break
    gens = []
    for a in axes:
        if continuous is not None and abs(a @ continuous) > 0.999:
            continue
        passed = {}
        for n in DISCRETE_ORDERS:
            if n in (4, 8) and not passed.get(n // 2):
                continue
            if n == 6 and not (passed.get(2) and passed.get(3)):
                continue
            passed[n] = tester.is_symmetry(rotation_about(a, 2 * np.pi / n, center))
            if passed[n]:
                gens.append(rotation_about(a, 2 * np.pi / n, center))
    group = _close_group(gens, asset.diameter)
    discrete = []
    for g in group[1:]:
        if continuous is not None:
            # skip elements equal (up to a rotation about the continuous axis) to a kept one
            kept = [np.eye(4)] + discrete
            if any(np.abs((k[:3, :3].T @ g[:3, :3]) @ continuous - continuous).max() < 1e-3 for k in kept):
                continue
        discrete.append(g)
    cont = [] if continuous is None else [{"axis": continuous.tolist(), "offset": center.tolist()}]
    return discrete, cont


def symmetry_transforms(symmetries_discrete, symmetries_continuous, max_step_rad: float = 0.01) -> np.ndarray:
    """(S, 4, 4) float64 model-frame symmetry transforms, identity first, metres; continuous
    symmetries discretised as bop_toolkit does (ceil(pi / max_step) steps over 2 pi)."""
    discrete = [np.eye(4)] + [np.asarray(s, float).reshape(4, 4) for s in symmetries_discrete]
    conts = np.eye(4)[None]
    for c in symmetries_continuous[:1]:
        steps = int(np.ceil(np.pi / max_step_rad))
        axis, offset = np.asarray(c["axis"], float), np.asarray(c.get("offset", [0, 0, 0]), float)
        angles = 2 * np.pi * np.arange(steps) / steps
        R = Rotation.from_rotvec(np.outer(angles, axis / np.linalg.norm(axis))).as_matrix()
        conts = np.tile(np.eye(4), (steps, 1, 1))
        conts[:, :3, :3] = R
        conts[:, :3, 3] = offset - R @ offset
    return np.concatenate([conts @ d for d in discrete])


def symmetry_reduced_angle_deg(T_query_m2c: np.ndarray, T_ref_m2c: np.ndarray, symmetries: np.ndarray) -> float:
    """Smallest geodesic angle (degrees) of the relative rotation R_ref (R_query S)^T over S in
    symmetries (S, 4, 4): the viewpoint change once equivalent poses are identified."""
    Rq, Rr = np.asarray(T_query_m2c)[:3, :3], np.asarray(T_ref_m2c)[:3, :3]
    M = Rq.T @ Rr  # angle(R_r S^T R_q^T) = angle(R_q^T R_r S^T)
    Rs = np.asarray(symmetries)[:, :3, :3]
    tr = np.einsum("ij,sij->s", M, Rs)  # trace(M S^T)
    cos = np.clip((tr - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(cos.max())))
