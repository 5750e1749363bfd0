"""Synthetic shapes for the classical-backend tests: a non-symmetric object (box + off-centre
cylinder + cone), a symmetric box, surface sampling with normals, and depth/RGB rendering by
Open3D ray casting. Everything is metres and deterministic from a numpy Generator."""
from __future__ import annotations

import numpy as np

from regtool._o3d import o3d
from regtool.geometry.se3 import make_transform, transform_points

K_TEST = np.array([[320.0, 0.0, 160.0], [0.0, 320.0, 120.0], [0.0, 0.0, 1.0]])
SHAPE_HW = (240, 320)


def asymmetric_mesh():
    """A ~0.14 m object without symmetry: 0.10 x 0.06 x 0.04 box, a cylinder standing on its top
    face off-centre, a cone lying against one side. Model frame roughly centred."""
    box = o3d.geometry.TriangleMesh.create_box(0.10, 0.06, 0.04)
    box.translate((-0.05, -0.03, -0.02))
    cyl = o3d.geometry.TriangleMesh.create_cylinder(radius=0.012, height=0.05, resolution=24)
    cyl.translate((0.028, 0.012, 0.02 + 0.025))
    cone = o3d.geometry.TriangleMesh.create_cone(radius=0.015, height=0.04, resolution=24)
    cone.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0.0, -np.pi / 2, 0.0)), center=(0, 0, 0))
    cone.translate((-0.05, 0.0, -0.005))
    mesh = box + cyl + cone
    mesh.compute_triangle_normals()
    return mesh


def symmetric_box_mesh(size=(0.10, 0.06, 0.04)):
    """A box with three distinct side lengths, centred: symmetric under the 180 deg turns about
    its axes (see box_symmetries)."""
    box = o3d.geometry.TriangleMesh.create_box(*size)
    box.translate(-np.asarray(size) / 2)
    box.compute_triangle_normals()
    return box


def box_symmetries() -> np.ndarray:
    """(4, 4, 4) model-frame symmetries of a centred box with distinct sides."""
    return np.stack([np.diag([1.0, 1, 1, 1]), np.diag([1.0, -1, -1, 1]),
                     np.diag([-1.0, 1, -1, 1]), np.diag([-1.0, -1, 1, 1])])


def sample_surface(mesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples of a mesh: (points (n, 3), outward unit normals (n, 3))."""
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    N = np.asarray(mesh.triangle_normals)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    return pts, N[tri]


def texture_colors(points_model: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 1], a smooth non-symmetric pattern of model-frame position."""
    p = points_model / 0.02
    return np.clip(0.5 + 0.5 * np.stack([np.sin(p[:, 0] + 0.3 * p[:, 1]), np.cos(1.3 * p[:, 1] - p[:, 2]),
                                         np.sin(0.7 * p[:, 2] + p[:, 0] * p[:, 1] * 0.1)], axis=1), 0, 1)


def cloud(points, normals=None, colors=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64))
    return pcd


def moved_pair(mesh, T_ref_from_query: np.ndarray, rng, n: int = 1500, noise: float = 0.0005,
               outlier_frac: float = 0.05):
    """Two independent surface samples of ``mesh``: the reference in the model frame, the query
    moved by inv(T_ref_from_query), with Gaussian noise (m) and uniform outliers in the query's
    box. Both carry outward normals. Returns (query PointCloud, ref PointCloud)."""
    pts_r, nrm_r = sample_surface(mesh, n, rng)
    pts_q, nrm_q = sample_surface(mesh, n, rng)
    T_query_from_ref = np.linalg.inv(T_ref_from_query)
    pts_q = transform_points(T_query_from_ref, pts_q) + rng.normal(scale=noise, size=pts_q.shape)
    nrm_q = nrm_q @ T_query_from_ref[:3, :3].T
    n_out = int(outlier_frac * n)
    lo, hi = pts_q.min(axis=0), pts_q.max(axis=0)
    out = rng.uniform(lo, hi, size=(n_out, 3))
    out_n = rng.normal(size=(n_out, 3))
    out_n /= np.linalg.norm(out_n, axis=1, keepdims=True)
    return cloud(np.vstack([pts_q, out]), np.vstack([nrm_q, out_n])), cloud(pts_r, nrm_r)


def render_view(mesh, T_model_to_cam: np.ndarray, K=K_TEST, shape=SHAPE_HW, noise: float = 0.0,
                rng=None, plane_z: float | None = 1.0):
    """Ray-cast depth (H, W) float metres (z), RGB (H, W, 3) uint8 from texture_colors, object
    mask (H, W) bool. A background plane at plane_z fills the rest of the depth."""
    H, W = shape
    m = o3d.geometry.TriangleMesh(mesh)
    m.transform(T_model_to_cam)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)), W, H)
    t = scene.cast_rays(rays)["t_hit"].numpy()
    dirs = rays.numpy()[..., 3:]
    mask = np.isfinite(t)
    depth = np.where(mask, t * dirs[..., 2], 0.0)
    pts_cam = dirs[mask] * t[mask][:, None]
    rgb = np.full((H, W, 3), 90, np.uint8)
    cols = texture_colors(transform_points(np.linalg.inv(T_model_to_cam), pts_cam))
    rgb[mask] = (cols * 255).astype(np.uint8)
    if noise > 0:
        depth[mask] += rng.normal(scale=noise, size=int(mask.sum()))
    if plane_z is not None:
        depth[~mask] = plane_z
    return depth, rgb, mask


def rendered_observations(mesh, poses, rng, noise: float = 0.0005) -> list:
    """One regtool.Observation per (4, 4) model-to-camera pose in ``poses``: ``render_view``
    depth (float metres, noise ``noise`` m), RGB and mask with K_TEST, in order."""
    import regtool

    views = []
    for T in poses:
        depth, rgb, mask = render_view(mesh, T, noise=noise, rng=rng)
        views.append(regtool.Observation(rgb=rgb, depth=depth, K=K_TEST, mask=mask, depth_scale=1.0))
    return views


def object_pose(R: np.ndarray, distance: float = 0.5) -> np.ndarray:
    """(4, 4) model-to-camera pose: rotation R, object centred on the optical axis."""
    return make_transform(R, [0.0, 0.0, distance])


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray, points_query: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, displacement m of the query points' centroid) of T_est vs T_gt."""
    from regtool.geometry.se3 import rotation_error_deg

    c = np.asarray(points_query).mean(axis=0)
    return rotation_error_deg(T_est, T_gt), float(np.linalg.norm(transform_points(T_est, c[None]) -
                                                                  transform_points(T_gt, c[None])))


def rotation_about(centre: np.ndarray, R: np.ndarray, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) turning by R about ``centre`` (3,) metres, then shifting by ``shift`` metres."""
    centre = np.asarray(centre, dtype=np.float64)
    return make_transform(R, centre - R @ centre + np.asarray(shift))
