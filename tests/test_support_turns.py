"""The supporting plane, the plane-constrained ICP and the ``support_turns`` backend, on a
ray-cast table scene: an L-shaped object (two boxes, no symmetry about the table's normal) resting
on a table, seen by two cameras, turned about the table's normal and moved along it in between."""
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import regtool
from regtool._o3d import o3d
from regtool.backends import get_backend
from regtool.backends.registry import BackendFailure
from regtool.backends.support_turns import initial_turns
from regtool.geometry.se3 import (
    invert_transform,
    rotation_error_deg,
    rotations_about_axis,
)
from regtool.geometry.support_plane import (
    SupportPlane,
    estimate_support_plane,
    fit_plane_ransac,
)
from regtool.preprocess import prepare_view
from regtool.refine.support_icp import support_icp

K = np.array([[320.0, 0, 160.0], [0, 320.0, 120.0], [0, 0, 1]])
SHAPE = (240, 320)


def _box(size, corner):
    return o3d.geometry.TriangleMesh.create_box(*size).translate(corner)


def _object_mesh():
    """An L of two boxes standing on z = 0 (world), metres."""
    return _box((0.10, 0.04, 0.06), (-0.05, -0.02, 0.0)) + _box((0.03, 0.08, 0.06), (0.02, 0.02, 0.0))


def _look_at(eye, target=(0.0, 0.0, 0.03)) -> np.ndarray:
    """(4, 4) world -> camera of a camera at ``eye`` looking at ``target``, world z up in the image."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])       # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def table_view(T_obj_world: np.ndarray, T_world_to_cam: np.ndarray) -> regtool.Observation:
    """Observation of the object (placed by T_obj_world on the table z = 0) and a 1.2 m table."""
    table = _box((1.2, 1.2, 0.02), (-0.6, -0.6, -0.02))
    obj = _object_mesh().transform(T_obj_world)
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in (table, obj):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh.transform(T_world_to_cam)))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)),
                                                              SHAPE[1], SHAPE[0])
    hit = scene.cast_rays(rays)
    depth = hit["t_hit"].numpy() * rays.numpy()[..., 5]
    ids = hit["geometry_ids"].numpy()
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    mask = ids == 1
    normals = hit["primitive_normals"].numpy()
    shade = (0.4 + 0.6 * np.abs(normals[..., 2]))[..., None]
    rgb = np.where(mask[..., None], np.array([200, 60, 40]) * shade, np.array([120, 120, 110]) * shade)
    rgb = np.clip(rgb + 40 * (normals[..., :1] > 0.5), 0, 255).astype(np.uint8)
    return regtool.Observation(rgb=rgb, depth=depth, mask=mask, K=K, depth_scale=1.0)


def _turned(yaw_deg: float, shift=(0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:2, 3] = shift
    return T


@pytest.fixture(scope="module")
def table_pair():
    """(query, ref, T_ref_from_query true, table normal in the ref camera)."""
    cam_q, cam_r = _look_at((0.35, -0.30, 0.35)), _look_at((-0.25, -0.40, 0.30))
    T_obj_q, T_obj_r = _turned(50.0, (0.03, -0.02)), _turned(0.0)
    query, ref = table_view(T_obj_q, cam_q), table_view(T_obj_r, cam_r)
    # object frame -> camera: cam @ T_obj; ref <- query = (cam_r T_obj_r) (cam_q T_obj_q)^-1
    T_true = cam_r @ T_obj_r @ invert_transform(cam_q @ T_obj_q)
    return query, ref, T_true, cam_r[:3, :3] @ np.array([0.0, 0.0, 1.0])


def test_ransac_plane_recovers_a_known_plane_among_outliers():
    rng = np.random.default_rng(0)
    normal = np.array([0.2, -0.5, 0.84])
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = rng.uniform(-0.5, 0.5, (700, 2))
    on_plane = uv[:, :1] * e1 + uv[:, 1:] * e2 + 0.8 * normal + rng.normal(0, 0.001, (700, 1)) * normal
    outliers = rng.uniform(-0.5, 1.5, (300, 3))
    n, d, inliers = fit_plane_ransac(np.concatenate([on_plane, outliers]), 0.005, 200, seed=1)
    n, d = (n, d) if n @ normal > 0 else (-n, -d)
    assert np.degrees(np.arccos(min(1.0, n @ normal))) < 0.5
    assert abs(d + 0.8) < 0.002          # normal . x = 0.8 on the plane
    assert inliers[:700].mean() > 0.97 and inliers[700:].mean() < 0.1


def test_support_plane_is_the_table_and_points_to_the_object(table_pair):
    _, ref, _, n_true = table_pair
    view = prepare_view(ref, name="ref")
    plane = estimate_support_plane(view)
    assert plane is not None
    assert np.degrees(np.arccos(min(1.0, plane.normal @ n_true))) < 1.0
    heights = plane.height(view.points)
    assert np.median(heights) > 0 and np.percentile(heights, 1) < 0.005    # standing on it


def test_no_support_plane_without_depth_around_the_mask(table_pair):
    _, ref, _, _ = table_pair
    depth = np.where(ref.mask, ref.depth, 0.0)
    alone = regtool.Observation(rgb=ref.rgb, depth=depth, mask=ref.mask, K=ref.K, depth_scale=1.0)
    assert estimate_support_plane(prepare_view(alone, name="ref")) is None
    with pytest.raises(BackendFailure, match="supporting plane"):
        get_backend("support_turns", {}).propose(prepare_view(alone, name="q"), prepare_view(ref, name="ref"), 0)


def test_initial_turns_put_the_planes_together_by_hand():
    n_q, n_r = np.array([0.0, -0.6, -0.8]), np.array([0.0, 0.8, -0.6])
    plane_q, plane_r = SupportPlane(n_q, 0.5, 1.0), SupportPlane(n_r, -0.2, 1.0)
    poses = initial_turns(plane_q, plane_r, np.array([0.0, 0.1, 0.7]), np.array([0.1, 0.0, 0.9]), 30.0)
    assert poses.shape == (12, 4, 4)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 3))
    for T in poses:
        assert np.allclose(T[:3, :3] @ n_q, n_r)                      # the normals agree
        moved = p @ T[:3, :3].T + T[:3, 3]
        assert np.allclose(plane_r.height(moved), plane_q.height(p))  # so do heights above the planes
    # consecutive candidates differ by the step, a turn about the reference's normal
    step = poses[1, :3, :3] @ poses[0, :3, :3].T
    assert np.allclose(step, rotations_about_axis(n_r, np.radians(30.0))[0])


def test_support_icp_keeps_tilt_and_height_and_finds_the_turn(table_pair):
    query, ref, T_true, n_r = table_pair
    qv, rv = prepare_view(query, name="q"), prepare_view(ref, name="ref")
    ref_pcd = rv.point_cloud()
    ref_pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.01, max_nn=30))
    dst, dst_n = np.asarray(ref_pcd.points), np.asarray(ref_pcd.normals)
    src = qv.points[::7]
    # start 12 deg off about the normal (through the object's centre) and 2 cm off along the table
    R = rotations_about_axis(n_r, np.radians(12.0))[0]
    along = np.cross(n_r, [1.0, 0, 0]) / np.linalg.norm(np.cross(n_r, [1.0, 0, 0]))
    off = np.eye(4)
    off[:3, :3], off[:3, 3] = R, rv.centre - R @ rv.centre + 0.02 * along
    start = off @ T_true
    poses, fit = support_icp(src, cKDTree(dst), dst_n, start[None], n_r, 0.03, 30, turn=True)
    T = poses[0]
    assert rotation_error_deg(T, T_true) < 1.0 and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.003
    assert fit[0] > 0.9
    # the moves are turns about n_r and shifts along the plane: tilt and height stay the start's
    assert np.allclose(n_r @ T[:3, :3], n_r @ start[:3, :3])
    assert np.isclose(n_r @ T[:3, 3], n_r @ start[:3, 3])


def test_backend_proposes_the_true_turn(table_pair):
    query, ref, T_true, _ = table_pair
    qv, rv = prepare_view(query, name="q"), prepare_view(ref, name="ref")
    candidates = get_backend("support_turns", {}).propose(qv, rv, 0)
    assert 2 <= len(candidates) <= 24 and candidates[0].source == "support_turns_0"
    errors = [rotation_error_deg(c.pose, T_true) for c in candidates]
    best = int(np.argmin(errors))
    assert errors[best] < 2.0
    assert np.linalg.norm(candidates[best].pose[:3, 3] - T_true[:3, 3]) < 0.005


def test_pool_member_candidates_compete_unrefined(table_pair):
    """In cvsi's pool every support turn is a candidate of the selection, and none of them is
    given the selection's free ICP (they come refined under the plane constraint)."""
    query, ref, _, _ = table_pair
    res = regtool.register(query, ref, pool=["support_turns"], stop_above=None, seed=0)
    names = res.info["selection_candidates"]
    assert "support_turns_0" in names and sum(n.startswith("support_turns_") for n in names) >= 2
    assert not any(n.startswith("support_turns") for n in res.info["candidate_refine"]["refined"])
    assert res.info["pool_run"]


def test_default_registers_the_upright_mustard_bottle_of_two_real_captures():
    """The four real-vs-real YCB-Video pairs of a mustard bottle standing on a table 48 deg apart
    (data_samples/real/ycbv_pairs): the default before support_turns was wrong on all of them
    (MSSD 0.18-1.17 d over seeds 0-2); now most are right. A rate over two method seeds with a
    margin of two pairs (3 of 4 per seed on the machine that set the default)."""
    from regtool.data.real_pairs import real_reference_pairs
    from regtool.eval.bench import pose_errors
    from tests._real_data import real_data

    pairs = [p for p in real_reference_pairs(real_data("ycbv_pairs"))
             if "mustard" in p.pair_id and p.rotation_deg < 60]
    assert len(pairs) == 4
    right = 0
    for seed in (0, 1):
        for pair in pairs:
            res = regtool.register(pair.query, pair.ref, seed=seed)
            T_query_obj = regtool.absolute_pose(res, pair.T_ref_m2c)
            right += pose_errors(T_query_obj, pair)["mssd"] < 0.1 * pair.diameter
    assert right >= 4
