"""MeshAsset: one renderable object model (metres, model frame) with its appearance and symmetries.

Appearance modes:
  "texture":   per-triangle UVs (F, 3, 2) into ``texture`` (OBJ convention, v = 0 at the bottom)
  "vertex":    per-vertex colours (V, 3) in [0, 1], interpolated barycentrically
  "triplanar": ``texture`` projected along the model axes (meshes without UVs), scale ``triplanar_scale``
  "constant":  one colour
Barycentric convention (Open3D RaycastingScene): hit = (1 - a - b) v0 + a v1 + b v2.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from regtool.data.textures import sample_texture


@dataclass
class MeshAsset:
    """vertices (V, 3) metres model frame, triangles (F, 3) int; see the module docstring for appearance.

    symmetries_discrete: list of (4, 4) metres model-frame transforms (identity excluded, BOP style);
    symmetries_continuous: list of {"axis": (3,), "offset": (3,) metres} (BOP style).
    """

    obj_id: str
    vertices: np.ndarray
    triangles: np.ndarray
    mode: str = "constant"
    triangle_uvs: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    color: np.ndarray = field(default_factory=lambda: np.array([0.6, 0.6, 0.6], np.float32))
    triplanar_scale: float = 10.0
    symmetries_discrete: list = field(default_factory=list)
    symmetries_continuous: list = field(default_factory=list)
    source: str = "procedural"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, np.int32)
        self._vertex_normals = None
        self._diameter = None
        self._hull_vertex_ids = None

    # ------------------------------------------------------------------ geometry
    @property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64 unit area-weighted vertex normals, model frame."""
        if self._vertex_normals is None:
            v, f = self.vertices, self.triangles
            fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
            vn = np.zeros_like(v)
            for k in range(3):
                np.add.at(vn, f[:, k], fn)
            self._vertex_normals = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        return self._vertex_normals

    @property
    def extents(self) -> np.ndarray:
        """(3,) metres: size of the model-frame axis-aligned bounding box."""
        return self.vertices.max(0) - self.vertices.min(0)

    @property
    def hull_vertex_ids(self) -> np.ndarray:
        """(H,) int indices of the vertices on the 3D convex hull (every vertex when the mesh is
        flat or degenerate). A projection's silhouette hull and the farthest vertex pair only need
        these; they stay valid under rigid motion and uniform scaling."""
        if self._hull_vertex_ids is None:
            from scipy.spatial import ConvexHull

            try:
                ids = ConvexHull(self.vertices).vertices
            except Exception:  # flat or degenerate meshes
                ids = np.arange(len(self.vertices))
            self._hull_vertex_ids = ids
        return self._hull_vertex_ids

    @property
    def diameter(self) -> float:
        """Metres: the largest distance between two vertices (exact over the convex hull)."""
        if self._diameter is None:
            from scipy.spatial.distance import pdist

            pts = self.vertices[self.hull_vertex_ids]
            if len(pts) > 3000:
                pts = pts[np.random.default_rng(0).choice(len(pts), 3000, replace=False)]
            self._diameter = float(pdist(pts).max()) if len(pts) > 1 else 0.0
        return self._diameter

    def transformed_vertices(self, T: np.ndarray) -> np.ndarray:
        """(V, 3) vertices mapped by (4, 4) T (``v @ R.T + t``)."""
        return self.vertices @ T[:3, :3].T + T[:3, 3]

    # ---------------------------------------------------------------- appearance
    def albedo(self, tri_ids: np.ndarray, bary: np.ndarray, points_model: np.ndarray | None = None,
               normals_model: np.ndarray | None = None) -> np.ndarray:
        """Surface colour (N, 3) float32 in [0, 1] at hits given by triangle ids (N,) and
        barycentric (N, 2) (a, b); triplanar mode also needs model-frame points and normals (N, 3)."""
        n = len(tri_ids)
        a, b = bary[:, 0:1], bary[:, 1:2]
        w = np.concatenate([1 - a - b, a, b], axis=1).astype(np.float32)
        if self.mode == "texture":
            uvs = self.triangle_uvs[tri_ids]  # (N, 3, 2)
            uv = np.einsum("nk,nkc->nc", w, uvs)
            return sample_texture(self.texture, uv)
        if self.mode == "vertex":
            cols = self.vertex_colors[self.triangles[tri_ids]]  # (N, 3, 3)
            return np.einsum("nk,nkc->nc", w, cols).astype(np.float32)
        if self.mode == "triplanar":
            if points_model is None or normals_model is None:
                f = self.triangles[tri_ids]
                points_model = np.einsum("nk,nkc->nc", w, self.vertices[f])
                normals_model = np.einsum("nk,nkc->nc", w, self.vertex_normals[f])
            s = self.triplanar_scale
            weights = np.abs(normals_model) ** 4
            weights /= np.maximum(weights.sum(1, keepdims=True), 1e-12)
            out = np.zeros((n, 3), np.float32)
            for axis, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
                uv = points_model[:, [i, j]] * s
                out += weights[:, axis:axis + 1].astype(np.float32) * sample_texture(self.texture, uv, wrap=True)
            return out
        return np.broadcast_to(np.asarray(self.color, np.float32), (n, 3)).copy()

    def vertex_albedo(self) -> np.ndarray:
        """(V, 3) float32 colour at each vertex (for vertex-coloured PLY export)."""
        if self.mode == "vertex":
            return self.vertex_colors.astype(np.float32)
        tri = np.full(len(self.vertices), -1, np.int64)
        corner = np.zeros(len(self.vertices), np.int64)
        for k in range(3):
            tri[self.triangles[:, k]] = np.arange(len(self.triangles))
            corner[self.triangles[:, k]] = k
        used = tri >= 0
        bary = np.zeros((len(self.vertices), 2))
        bary[corner == 1, 0] = 1.0
        bary[corner == 2, 1] = 1.0
        out = np.tile(np.asarray(self.color, np.float32), (len(self.vertices), 1))
        if used.any():
            out[used] = self.albedo(tri[used], bary[used], self.vertices[used], self.vertex_normals[used])
        return out

    # ------------------------------------------------------------------ sampling
    def sample_surface(self, n: int, rng: np.random.Generator, with_color: bool = False):
        """Area-uniform surface samples: (n, 3) metres model frame [, (n, 3) float32 albedo]."""
        v, f = self.vertices, self.triangles
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        tri = rng.choice(len(f), n, p=area / area.sum())
        r1, r2 = rng.uniform(size=(2, n))
        s = np.sqrt(r1)
        bary = np.stack([s * (1 - r2), s * r2], axis=1)  # (a, b) uniform on the triangle
        w0 = 1 - bary[:, 0] - bary[:, 1]
        pts = (w0[:, None] * v[f[tri, 0]] + bary[:, 0:1] * v[f[tri, 1]] + bary[:, 1:2] * v[f[tri, 2]])
        if not with_color:
            return pts
        return pts, self.albedo(tri, bary)

    def model_points(self, n: int = 2000, seed: int = 0) -> np.ndarray:
        """(n, 3) float64 metres: deterministic area-uniform surface samples (for ADD/MSSD/MSPD)."""
        return self.sample_surface(n, np.random.default_rng(seed))

    def area(self) -> float:
        v, f = self.vertices, self.triangles
        return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())

    def to_open3d(self):
        """Legacy ``o3d.geometry.TriangleMesh`` in metres, with vertex colours (albedo)."""
        from regtool._o3d import o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))
        mesh.vertex_colors = o3d.utility.Vector3dVector(self.vertex_albedo().astype(np.float64))
        return mesh
