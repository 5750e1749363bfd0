"""A 3DMatch-style pair of room fragments, made procedurally (no data file; deterministic from a seed).

A room (floor, four walls, ceiling) with furniture: cabinets, a table on legs, a sofa, bins and a
lamp (cylinders), a ball and a ring (sphere, torus). A FRAGMENT is what a depth camera sees along
a short sweep (``FRAME_YAWS_DEG``: a few frames panning about its eye), ray-cast with
``o3d.t.geometry.RaycastingScene``, back-projected with Kinect-like depth noise (axial sigma
growing with the square of the depth, Nguyen et al. 2012) and fused into the first frame's camera
coordinates at a 1 cm grid, as 3DMatch fuses its fragments. The two fragments of a pair look at
overlapping parts of the room from eyes about a metre apart and 25-45 deg turned.

    query, ref, T_ref_from_query = room_fragment_pair(seed)

Written for regtool's tests (Apache-2.0, as the project).
"""
from __future__ import annotations

import numpy as np

from regtool._o3d import o3d

FRAME_YAWS_DEG = (-10.0, 10.0)   # the sweep of one fragment about its camera's eye
FUSE_VOXEL_M = 0.01
MAX_DEPTH_M = 3.5   # the fusion's depth range
SMALL = {"size": (3.2, 3.8, 2.5), "yaws_deg": (0.0,), "max_depth": 3.0}
DRIFT_DEG_PER_M = 0.4   # the bend of a fragment (the fusion's drift), deg per metre across the view


def _box(size, corner, yaw=0.0):
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    if yaw:
        mesh.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0, 0, yaw]), center=np.asarray(size) / 2)
    return mesh.translate(corner)


def room_meshes(seed: int, size=(4.0, 5.0, 2.6)):
    """Legacy TriangleMeshes of a furnished room of ``size`` (x, y, z) m, jittered by ``seed``."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = np.asarray(size) * rng.uniform(0.9, 1.1, 3)
    w = 0.03
    parts = [_box((sx, sy, w), (0, 0, -w)), _box((sx, sy, w), (0, 0, sz)),          # floor, ceiling
             _box((w, sy, sz), (-w, 0, 0)), _box((w, sy, sz), (sx, 0, 0)),          # side walls
             _box((sx, w, sz), (0, -w, 0)), _box((sx, w, sz), (0, sy, 0))]          # end walls
    # cabinets against the walls
    for _ in range(3):
        d = rng.uniform([0.4, 0.35, 0.6], [1.0, 0.6, 1.8])
        if rng.random() < 0.5:
            parts.append(_box(d, (rng.uniform(0.2, sx - d[0] - 0.2), sy - d[1], 0)))
        else:
            parts.append(_box(d[[1, 0, 2]], (0, rng.uniform(0.2, sy - d[0] - 0.2), 0)))
    # a table on four legs
    tx, ty = rng.uniform([0.9, 1.2], [sx - 1.9, sy - 2.2])
    tw, td, th = rng.uniform([1.0, 0.6, 0.7], [1.4, 0.9, 0.8])
    parts.append(_box((tw, td, 0.04), (tx, ty, th)))
    for lx, ly in ((0.05, 0.05), (tw - 0.1, 0.05), (0.05, td - 0.1), (tw - 0.1, td - 0.1)):
        parts.append(_box((0.05, 0.05, th), (tx + lx, ty + ly, 0)))
    # a sofa: seat, back, arms
    fx, fy = rng.uniform([sx - 1.2, 0.5], [sx - 1.0, sy - 2.5])
    parts += [_box((0.9, 2.0, 0.45), (fx, fy, 0)), _box((0.25, 2.0, 0.9), (fx + 0.85, fy, 0)),
              _box((0.9, 0.2, 0.65), (fx, fy, 0)), _box((0.9, 0.2, 0.65), (fx, fy + 1.8, 0))]
    # boxes on the floor, bins, a lamp, a ball on the table, a ring
    for _ in range(4):
        d = rng.uniform([0.2, 0.2, 0.15], [0.6, 0.5, 0.6])
        parts.append(_box(d, (*rng.uniform([0.3, 0.3], [sx - 0.9, sy - 0.9]), 0), yaw=rng.uniform(0, np.pi)))
    for _ in range(2):
        r, h = rng.uniform([0.12, 0.3], [0.25, 0.6])
        parts.append(o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=40).translate(
            (*rng.uniform([0.4, 0.4], [sx - 0.4, sy - 0.4]), h / 2)))
    lamp = rng.uniform([0.3, 0.3], [sx - 0.3, sy - 0.3])
    parts.append(o3d.geometry.TriangleMesh.create_cylinder(0.03, 1.6).translate((*lamp, 0.8)))
    parts.append(o3d.geometry.TriangleMesh.create_cone(0.25, 0.3, resolution=40).translate((*lamp, 1.5)))
    parts.append(o3d.geometry.TriangleMesh.create_sphere(0.15, resolution=30).translate(
        (tx + tw / 2, ty + td / 2, th + 0.19)))
    parts.append(o3d.geometry.TriangleMesh.create_torus(0.3, 0.08, 40, 20).translate(
        (*rng.uniform([0.6, 0.6], [sx - 0.6, sy - 0.6]), 0.08)))
    return parts, np.array([sx, sy, sz])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) T_world_from_cam of an OpenCV camera (x right, y down, z forward) at eye looking at target."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def depth_frame(scene, T_world_cam, rng, width=240, height=180, f=210.0, max_depth=MAX_DEPTH_M) -> np.ndarray:
    """Points (N, 3) in the camera frame of one noisy depth frame (Kinect-like noise, 0.4 m to max_depth)."""
    v, u = np.mgrid[0:height, 0:width]
    rays_cam = np.stack([(u - width / 2 + 0.5) / f, (v - height / 2 + 0.5) / f, np.ones(u.shape)], -1).reshape(-1, 3)
    dirs = rays_cam @ T_world_cam[:3, :3].T
    rays = np.hstack([np.broadcast_to(T_world_cam[:3, 3], dirs.shape), dirs]).astype(np.float32)
    z = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)   # unit-z rays: t is depth
    keep = np.isfinite(z) & (z > 0.4) & (z < max_depth)
    z = z[keep]
    z = z + rng.normal(size=z.shape) * (0.0012 + 0.0019 * (z - 0.4) ** 2)
    return rays_cam[keep] * z[:, None]


def fragment(scene, T_world_cam0, rng, yaws_deg=FRAME_YAWS_DEG, max_depth=MAX_DEPTH_M,
             drift_deg_per_m: float = DRIFT_DEG_PER_M) -> o3d.geometry.PointCloud:
    """The frames of a sweep about the eye of T_world_cam0, fused in camera 0's frame at FUSE_VOXEL_M."""
    clouds = []
    for yaw in np.radians(yaws_deg):
        R = o3d.geometry.get_rotation_matrix_from_xyz([0, yaw, 0])   # pan about the camera's y (down) axis
        T_cam0_cam = np.eye(4)
        T_cam0_cam[:3, :3] = R
        clouds.append(depth_frame(scene, T_world_cam0 @ T_cam0_cam, rng, max_depth=max_depth) @ R.T)
    pts = np.concatenate(clouds)
    # the fusion's camera track drifts along the sweep: the fragment is bent, not quite rigid
    # (each point turned about the camera's y axis by drift_deg_per_m x its x coordinate)
    a = np.radians(drift_deg_per_m) * pts[:, 0]
    pts = np.stack([np.cos(a) * pts[:, 0] + np.sin(a) * pts[:, 2], pts[:, 1],
                    -np.sin(a) * pts[:, 0] + np.cos(a) * pts[:, 2]], axis=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return pcd.voxel_down_sample(FUSE_VOXEL_M)


def room_fragment_pair(seed: int = 0, size=(4.0, 5.0, 2.6), yaws_deg=FRAME_YAWS_DEG, max_depth=MAX_DEPTH_M):
    """(query PointCloud, ref PointCloud, T_ref_from_query (4, 4)): two fragments of one room of
    about ``size`` m, each a sweep of ``yaws_deg`` seen to ``max_depth`` m, deterministic from ``seed``.
    ``SMALL`` keyword arguments: a smaller pair (about 8k points at a 2.5 cm voxel) for quick tests."""
    parts, (sx, sy, sz) = room_meshes(seed, size)
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in parts:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rng = np.random.default_rng(1000 + seed)
    centre = np.array([sx / 2, sy / 2, 0.5]) + rng.uniform(-0.3, 0.3, 3) * [1, 1, 0]
    # the reference camera in a corner looking at the room's middle, the query one about a metre
    # along the wall and turned by the angle between the two lines of sight (35-55 deg)
    ref_eye = np.array([0.5, 0.5, 1.5]) + rng.uniform(-0.15, 0.15, 3)
    angle = np.radians(rng.uniform(35.0, 55.0))
    offset = ref_eye[:2] - centre[:2]
    c, s = np.cos(angle), np.sin(angle)
    query_eye = np.r_[centre[:2] + np.array([[c, -s], [s, c]]) @ offset * rng.uniform(0.85, 1.0),
                      ref_eye[2] + rng.uniform(-0.2, 0.2)]
    query_eye[:2] = np.clip(query_eye[:2], 0.3, [sx - 0.3, sy - 0.3])   # inside the room
    T_w_ref = look_at(ref_eye, centre)
    T_w_query = look_at(query_eye, centre + rng.uniform(-0.4, 0.4, 3) * [1, 1, 0.3])
    ref = fragment(scene, T_w_ref, rng, yaws_deg, max_depth)
    query = fragment(scene, T_w_query, rng, yaws_deg, max_depth)
    return query, ref, np.linalg.inv(T_w_ref) @ T_w_query


def overlap(query, ref, T_ref_from_query, distance: float = 0.05) -> float:
    """Fraction of query points within ``distance`` m of the reference under the true pose."""
    moved = o3d.geometry.PointCloud(query).transform(T_ref_from_query)
    d = np.asarray(moved.compute_point_cloud_distance(ref))
    return float(np.mean(d < distance))
