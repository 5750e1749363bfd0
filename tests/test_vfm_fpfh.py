"""Backend vfm_fpfh: frozen image features + FPFH, deterministic RANSAC."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import regtool
from regtool._o3d import o3d
from regtool.backends.registry import make_options
from regtool.backends.fpfh import FpfhOptions, fpfh_cloud
from regtool.backends.vfm_fpfh import (VfmFpfhBackend, fused_similarity, match_similarity,
                                      project_points)
from regtool.errors import InputError
from regtool.geometry.se3 import make_transform, rotation_error_deg, transform_points
from regtool.preprocess import prepare_pair
from tests._classical_shapes import asymmetric_mesh

K = np.array([[320.0, 0.0, 160.0], [0.0, 320.0, 120.0], [0.0, 0.0, 1.0]])
HW = (240, 320)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    torch.set_num_threads(1)


def texture(points_model: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in [0, 1]: a fixed sum of random plane waves of model-frame position (about
    2 cm wavelength), with no symmetry of its own."""
    rng = np.random.default_rng(7)
    freq = rng.normal(size=(3, 4, 3)) * 2 * np.pi / 0.025
    phase = rng.uniform(0, 2 * np.pi, size=(3, 4))
    waves = np.sin(np.einsum("cwk,nk->ncw", freq, points_model) + phase).mean(axis=2)
    return np.clip(0.5 + 0.9 * waves, 0, 1)


def render(mesh, T_m2c):
    """Ray-cast (rgb (H, W, 3) uint8, depth (H, W) float metres, mask (H, W) bool) of a textured
    mesh in front of a grey plane at 1 m."""
    m = o3d.geometry.TriangleMesh(mesh)
    m.transform(T_m2c)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)),
                                                              HW[1], HW[0])
    t = scene.cast_rays(rays)["t_hit"].numpy()
    dirs = rays.numpy()[..., 3:]
    mask = np.isfinite(t)
    depth = np.where(mask, t * dirs[..., 2], 1.0)
    rgb = np.full(HW + (3,), 100, np.uint8)
    hits = dirs[mask] * t[mask][:, None]
    rgb[mask] = (texture(transform_points(np.linalg.inv(T_m2c), hits)) * 255).astype(np.uint8)
    return rgb, depth, mask


def observation(mesh, T_m2c):
    rgb, depth, mask = render(mesh, T_m2c)
    return regtool.Observation(rgb=rgb, depth=depth, K=K, mask=mask, depth_scale=1.0)


def relative_pair(mesh, angle_deg, axis, seed=0):
    """(query, ref, T_ref_from_query): the query shows the object turned by angle_deg about axis."""
    R_ref = Rotation.from_euler("xyz", [30, -20, 15], degrees=True).as_matrix()
    R_delta = Rotation.from_rotvec(np.deg2rad(angle_deg) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    T_ref = make_transform(R_ref, [0.01, -0.01, 0.5])
    T_query = make_transform(R_delta @ R_ref, [-0.02, 0.01, 0.55])
    return observation(mesh, T_query), observation(mesh, T_ref), T_ref @ np.linalg.inv(T_query)


@pytest.mark.parametrize("angle_deg, axis", [(0, (0, 0, 1)), (30, (0, 1, 0)), (45, (1, 1, 0))])
def test_recovers_known_motions_of_a_textured_object(angle_deg, axis):
    """A rate over RANSAC seeds, at least 2 of 3: the 4%-voxel RANSAC pose scatters by a few
    degrees with the draw (measured over 48 seeds at 30 deg: up to 4.7 deg, 4 of 48 above 4 deg),
    so one seed's pose against 5 deg is a bet on that draw (and on the features' last bits)."""
    query, ref, T_gt = relative_pair(asymmetric_mesh(), angle_deg, axis)
    ok, errors = 0, []
    for seed in (0, 1, 2):
        res = regtool.register(query, ref, method="vfm_fpfh", seed=seed)
        rot = rotation_error_deg(res.transformation[:3, :3], T_gt[:3, :3])
        # ADD-like error on the query's object points: below 5% of the ~0.14 m object
        pts = res.query_points
        add = np.mean(np.linalg.norm(transform_points(res.transformation, pts) - transform_points(T_gt, pts), axis=1))
        ok += rot < 5.0 and add < 0.007
        errors.append((rot, add))
        assert res.confidence > 0.5
        for stage in ("backbone", "features", "matching", "ransac", "total"):
            assert stage in res.timings
    assert ok >= 2, errors


def test_same_inputs_and_seed_give_the_same_pose_and_other_seeds_also_recover_the_motion():
    query, ref, T_gt = relative_pair(asymmetric_mesh(), 40, (1, 0, 1))
    q_view, r_view = prepare_pair(query, ref)
    opts = make_options(VfmFpfhBackend, {"icp": "point_to_plane"})
    runs = [VfmFpfhBackend(opts).estimate(q_view, r_view, seed=3) for _ in range(2)]
    # the seeded RANSAC is exact; Open3D's multi-threaded ICP may differ in the last bits
    assert np.allclose(runs[0].transformation, runs[1].transformation, atol=1e-9)
    assert np.array_equal(runs[0].correspondences, runs[1].correspondences)
    other = VfmFpfhBackend(opts).estimate(q_view, r_view, seed=4)
    # RANSAC fits a 4%-voxel cloud, so seeds differ by a few degrees; the built-in ICP brings both to the truth
    for T in (runs[0].transformation, other.transformation):
        assert rotation_error_deg(T[:3, :3], T_gt[:3, :3]) < 2.0


def test_runs_on_the_real_frame_and_registers_it_to_itself(real_frame):
    f = real_frame
    label_id = next(o["label_id"] for o in f["objects"] if o["name"] == "025_mug")
    mask = f["label"] == label_id
    obs = regtool.Observation(rgb=f["rgb"], depth=f["depth"], K=f["K"], mask=mask, depth_scale=f["depth_scale"])
    res = regtool.register(obs, obs, method="vfm_fpfh", refine="point_to_plane")
    assert np.all(np.isfinite(res.transformation))
    assert rotation_error_deg(res.transformation[:3, :3], np.eye(3)) < 2.0
    assert np.linalg.norm(res.transformation[:3, 3]) < 0.003
    assert 0.0 <= res.confidence <= 1.0 and res.fitness > 0.9


def test_bad_inputs_raise_input_error():
    query, ref, _ = relative_pair(asymmetric_mesh(), 10, (0, 0, 1))
    no_rgb = regtool.Observation(depth=query.depth, K=K, mask=query.depth < 0.9, depth_scale=1.0)
    with pytest.raises(InputError, match="rgb"):
        regtool.register(no_rgb, ref, method="vfm_fpfh")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).normal(size=(100, 3))))
    with pytest.raises(InputError, match="RGB-D"):
        regtool.register(pcd, pcd, method="vfm_fpfh")
    with pytest.raises(InputError, match="fusion_weight"):
        regtool.register(query, ref, method="vfm_fpfh", fusion_weight=1.5)
    with pytest.raises(InputError, match="stages"):
        regtool.register(query, ref, method="vfm_fpfh", stages="s8,s64")
    with pytest.raises(InputError, match="matching"):
        regtool.register(query, ref, method="vfm_fpfh", matching="best")
    with pytest.raises(InputError, match="unknown option"):
        regtool.register(query, ref, method="vfm_fpfh", fusion=0.3)
    with pytest.raises(InputError, match="backbone"):
        regtool.register(query, ref, method="vfm_fpfh", backbone="dinov3_vitb16")
    with pytest.raises(InputError, match="does not exist"):
        regtool.register(query, ref, method="vfm_fpfh", backbone_weights="/nonexistent/weights.pth")


def test_projection_inverts_the_back_projection_of_pixel_centres():
    # pixel (u, v) = (200, 50) at depth 0.8 m back-projects to x = (200 - 160) 0.8 / 320 = 0.1,
    # y = (50 - 120) 0.8 / 320 = -0.175
    pts = np.array([[0.1, -0.175, 0.8], [0.0, 0.0, 0.5]])
    assert np.allclose(project_points(pts, K), [[200.0, 50.0], [160.0, 120.0]])


def test_geometric_front_end_is_fpfh_ransacs_and_image_features_sit_at_the_voxel_points():
    query, ref, _ = relative_pair(asymmetric_mesh(), 20, (0, 1, 0))
    q_view, r_view = prepare_pair(query, ref)
    backend = VfmFpfhBackend(make_options(VfmFpfhBackend, {}))
    out = backend.estimate(q_view, r_view, seed=0)
    down, _ = fpfh_cloud(q_view, 0.04 * r_view.extent, FpfhOptions())
    assert np.array_equal(out.query_points, np.asarray(down.points))   # voxel averages, not raw points
    feats = backend.image_features([q_view], [out.query_points])[0]
    assert feats.shape == (len(out.query_points), 40 + 112 + 320)
    assert np.allclose(np.linalg.norm(feats, axis=1), 1.0)
    # a voxel point and the raw point nearest to it project to nearby pixels: similar features
    raw = q_view.points[np.argmin(np.linalg.norm(q_view.points - out.query_points[0], axis=1))]
    near = backend.image_features([q_view], [raw[None]])[0][0]
    assert feats[0] @ near > 0.9


def test_fusion_weight_blends_the_two_cosine_similarities():
    fq, fr = np.array([[1.0, 0.0], [0.0, 2.0]]), np.array([[3.0, 0.0], [1.0, 1.0]])
    vq, vr = np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[0.0, 5.0], [1.0, 0.0]])
    cos_f = np.array([[1.0, 0.5 ** 0.5], [0.0, 0.5 ** 0.5]])
    cos_v = np.array([[1.0, 0.0], [0.0, 1.0]])
    for w in (0.0, 0.3, 1.0):
        sim = fused_similarity(fq, fr, vq if w else None, vr if w else None, w, centre_fpfh=False, centre_vfm=False)
        assert np.allclose(sim, (1 - w) * cos_f + w * cos_v)


def test_mutual_matching_keeps_only_pairs_that_choose_each_other():
    sim = np.array([[0.9, 0.1, 0.0],
                    [0.8, 0.2, 0.1],     # prefers ref 0, but ref 0 prefers query 0
                    [0.0, 0.3, 0.7]])
    corr, scores = match_similarity(sim, "mutual", min_mutual=1)
    assert corr.tolist() == [[0, 0], [2, 2]]
    assert np.allclose(scores, [0.9, 0.7])
    corr_nn, _ = match_similarity(sim, "nn")
    assert sorted(corr_nn.tolist()) == [[0, 0], [1, 0], [2, 2]]


def test_an_unavailable_or_unknown_device_is_an_input_error():
    import torch

    from regtool.backends.registry import get_backend
    from regtool.errors import InputError

    with pytest.raises(InputError, match="device"):
        get_backend("vfm_fpfh", {"device": "tpu"})
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA device"):
            get_backend("vfm_fpfh", {"device": "cuda"})
