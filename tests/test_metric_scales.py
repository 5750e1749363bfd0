"""Metric scales: every backend length given as a fraction of the reference extent (``*_rel``)
also takes a value in metres that wins; res.info["scale"] says which one a backend used; a
scene-sized pair (a room of boxes, 3-4 m across) registers with a metric voxel."""
import numpy as np
import pytest

import regtool
from regtool import InputError
from regtool._o3d import o3d
from regtool.geometry import invert_transform, rotation_error_deg, translation_error
from regtool.scales import LARGE_EXTENT_M, resolve_lengths
from tests._scene_pair import look_at


class _Opts:
    voxel_rel, voxel = 0.04, None
    radius_rel, radius = 0.1, 0.3


def test_a_metric_length_wins_over_its_relative_twin():
    lengths, info = resolve_lengths(_Opts(), 2.0, ("voxel", "radius"))
    assert lengths == {"voxel": pytest.approx(0.08), "radius": 0.3}
    assert info["sources"] == {"voxel": "relative", "radius": "metric"}
    assert info["source"] == "relative" and info["extent"] == 2.0 and info["voxel"] == pytest.approx(0.08)


def test_relative_scales_of_a_reference_wider_than_a_metre_get_a_note():
    _, small = resolve_lengths(_Opts(), 0.2, ("voxel",))
    _, large = resolve_lengths(_Opts(), LARGE_EXTENT_M + 2.0, ("voxel",))
    opts = _Opts()
    opts.voxel = 0.025
    _, metric = resolve_lengths(opts, LARGE_EXTENT_M + 2.0, ("voxel",))
    assert "note" not in small and "note" not in metric
    assert "voxel=0.025" in large["note"]


# ------------------------------------------------------------------ object-sized pair
def _object_pair():
    """A box-and-sphere object (about 0.2 m) seen twice, 20 deg apart: PointClouds in metres."""
    mesh = o3d.geometry.TriangleMesh.create_box(0.12, 0.08, 0.05)
    mesh += o3d.geometry.TriangleMesh.create_sphere(0.03).translate([0.12, 0.08, 0.05])
    mesh += o3d.geometry.TriangleMesh.create_cylinder(0.015, 0.1).translate([0.0, 0.08, 0.05])
    o3d.utility.random.seed(3)
    ref = np.asarray(mesh.sample_points_uniformly(4000).points) + [0.0, 0.0, 0.6]
    angle = np.radians(20.0)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.02, -0.01, 0.01]
    query = (ref - T[:3, 3]) @ R   # ref = query @ R.T + t
    as_cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    return as_cloud(query), as_cloud(ref)


METRIC_TWINS = {
    "fpfh_ransac": {"voxel": 0.04},
    "fpfh_fgr": {"voxel": 0.04},
    "ppf": {"voxel": 0.05, "normal_radius": 0.04, "cluster_translation": 0.1},
    "icp": {"voxel": 0.01, "initial_distance": 0.2, "fitness_distance": 0.02},
}


@pytest.mark.parametrize("method", sorted(METRIC_TWINS))
def test_metric_options_equal_to_the_relative_defaults_give_the_same_pose(method):
    q, r = _object_pair()
    default = regtool.register(q, r, method=method)
    extent = default.info["ref_extent"]
    metric = {name: rel * extent for name, rel in METRIC_TWINS[method].items()}
    res = regtool.register(q, r, method=method, **metric)
    np.testing.assert_allclose(res.transformation, default.transformation, atol=1e-9)
    assert default.info["scale"]["source"] == "relative"
    assert res.info["scale"]["source"] == "metric"
    assert set(res.info["scale"]["sources"].values()) == {"metric"}
    assert res.info["scale"]["voxel"] == pytest.approx(metric["voxel"])


def test_a_metric_voxel_changes_what_fpfh_ransac_uses():
    q, r = _object_pair()
    res = regtool.register(q, r, method="fpfh_ransac", voxel=0.005)
    assert res.info["voxel"] == 0.005 and res.info["scale"]["source"] == "metric"
    assert res.info["distance_threshold"] == pytest.approx(1.5 * 0.005)


@pytest.mark.parametrize("value", [-0.01, 0.0, float("nan"), float("inf"), True, "2cm"])
@pytest.mark.parametrize("method", ["fpfh_ransac", "ppf_icp", "icp"])
def test_a_bad_metric_length_is_an_input_error_naming_it(method, value):
    q, r = _object_pair()
    with pytest.raises(InputError, match="voxel"):
        regtool.register(q, r, method=method, voxel=value)


def test_metric_preprocessing_gates_are_validated():
    from regtool.preprocess import PreprocessOptions

    assert PreprocessOptions(median_gate=0.5).median_gate == 0.5
    with pytest.raises(InputError, match="gate_radius"):
        PreprocessOptions.from_any({"gate_radius": -1.0})


def test_a_metric_median_gate_cuts_the_query_where_the_relative_one_would_not():
    from regtool.preprocess import PreprocessOptions, prepare_view

    # a near patch at 1.0 m (50 columns) and a far one at 1.3 m (30 columns), both inside the mask
    H, W = 60, 80
    depth = np.full((H, W), 1.0)
    depth[:, 50:] = 1.3
    obs = regtool.Observation(rgb=None, depth=depth, K=np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]),
                              mask=np.ones((H, W), bool), depth_scale=1.0)
    relative = prepare_view(obs, PreprocessOptions(edge_threshold_rel=0, erosion_px=0), ref_extent=1.0)
    metric = prepare_view(obs, PreprocessOptions(edge_threshold_rel=0, erosion_px=0, median_gate=0.1,
                                                 gate_query_to_ref=False), ref_extent=1.0)
    assert relative.points[:, 2].max() == pytest.approx(1.3)     # 1.5 x 1 m gate keeps both
    z = metric.points[:, 2]
    assert np.ptp(z) == pytest.approx(0.0) and len(z) == H * 50   # a 0.1 m gate keeps the near patch


# ------------------------------------------------------------------ scene-sized pair
def _room_scene(seed: int = 5, size=(3.2, 2.8), n_boxes: int = 9, corridor: bool = False):
    """A size[0] x size[1] m room (floor, two walls; a corridor: the floor between two long walls)
    with ``n_boxes`` boxes of random sizes standing on the floor: a RaycastingScene."""
    rng = np.random.default_rng(seed)
    sx, sy = size
    parts = [o3d.geometry.TriangleMesh.create_box(sx, sy, 0.02).translate([0, 0, -0.02]),
             o3d.geometry.TriangleMesh.create_box(0.02, sy, 2.2).translate([-0.02, 0, 0])]
    if corridor:
        parts.append(o3d.geometry.TriangleMesh.create_box(0.02, sy, 2.2).translate([sx, 0, 0]))
    else:
        parts.append(o3d.geometry.TriangleMesh.create_box(sx, 0.02, 2.2).translate([0, sy, 0]))
    for _ in range(n_boxes):
        box_size = rng.uniform([0.15, 0.15, 0.1], [0.7, 0.6, 0.9])
        box = o3d.geometry.TriangleMesh.create_box(*box_size)
        box.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0, 0, rng.uniform(0, np.pi)]), center=box_size / 2)
        low, high = np.array([0.2, 0.6]) * [sx / 3.2, sy / 2.8], np.array([sx - 0.6, sy - 0.4])
        parts.append(box.translate(np.r_[rng.uniform(low, high) - box_size[:2] / 2, 0.0]))
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in parts:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def _depth_camera_cloud(scene, T_world_cam, rng, width=200, height=150, f=150.0, noise_m=0.003):
    """Points (N, 3) in the camera frame seen by a pinhole camera at T_world_cam, with depth noise."""
    v, u = np.mgrid[0:height, 0:width]
    rays_cam = np.stack([(u - width / 2) / f, (v - height / 2) / f, np.ones_like(u, float)], axis=-1).reshape(-1, 3)
    dirs = rays_cam @ T_world_cam[:3, :3].T
    rays = np.hstack([np.broadcast_to(T_world_cam[:3, 3], dirs.shape), dirs]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(t)
    z = t[hit] + rng.normal(scale=noise_m, size=hit.sum())   # rays have unit z: t is the depth
    return rays_cam[hit] * z[:, None]


# (scene kwargs, (ref eye, ref target), (query eye, query target)): two overlapping views each, the
# query camera 0.4-0.5 m aside of the reference one and turned by about 20 deg
SCENES = {
    "room": ({}, ([3.0, -0.6, 1.6], [1.4, 1.6, 0.3]), ([2.6, -0.9, 1.4], [1.8, 1.7, 0.4])),
    "room_b": ({"seed": 7}, ([3.0, -0.6, 1.6], [1.4, 1.6, 0.3]), ([2.6, -0.9, 1.4], [1.8, 1.7, 0.4])),
    "corridor": ({"seed": 11, "size": (1.8, 8.0), "n_boxes": 8, "corridor": True},
                 ([0.9, -0.5, 1.5], [0.9, 4.0, 0.5]), ([1.3, 0.0, 1.4], [0.2, 4.5, 0.6])),
}


def scene_pair(name: str):
    """Two views of SCENES[name]: (query PointCloud, ref PointCloud, T_ref_from_query (4, 4))."""
    scene_kwargs, (ref_eye, ref_target), (query_eye, query_target) = SCENES[name]
    scene, rng = _room_scene(**scene_kwargs), np.random.default_rng(0)
    T_w_ref = look_at(np.array(ref_eye, float), ref_target)
    T_w_query = look_at(np.array(query_eye, float), query_target)
    as_cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    query = as_cloud(_depth_camera_cloud(scene, T_w_query, rng))
    ref = as_cloud(_depth_camera_cloud(scene, T_w_ref, rng))
    return query, ref, invert_transform(T_w_ref) @ T_w_query


@pytest.fixture(scope="module")
def room_pair():
    return scene_pair("room")


def _errors(res, T_true):
    return rotation_error_deg(res.transformation, T_true), translation_error(res.transformation, T_true)


def test_the_room_pair_is_scene_sized_and_its_views_differ(room_pair):
    query, ref, T_true = room_pair
    assert regtool.register(query, ref, method="icp", max_iterations=1).info["ref_extent"] > 3.0
    assert rotation_error_deg(T_true, np.eye(4)) > 15.0 and np.linalg.norm(T_true[:3, 3]) > 0.3


def _successes(query, ref, T_true, seeds, method="fpfh_ransac", results=None, **options) -> list:
    """The seeds whose pose is within 2 deg and 5 cm of T_true, with a metric 2.5 cm voxel
    (``results``, a dict, receives each seed's RegistrationResult)."""
    good = []
    for seed in seeds:
        res = regtool.register(query, ref, method=method, voxel=0.025, seed=seed, **options)
        if results is not None:
            results[seed] = res
        rot_deg, trans_m = _errors(res, T_true)
        if rot_deg < 2.0 and trans_m < 0.05:
            good.append(seed)
    return good


# Measured on the room pair (seeds 0-59, 1 and 2 threads): 60 of 60 within 2 deg / 5 cm, the worst
# at 0.6 deg / 2.7 cm; the slow tests below ask 15 of 16 on two rooms. So 4 of 6 seeds: even a 5%
# miss rate would fail it about 0.2% of the time.
def test_fpfh_ransac_registers_a_room_with_a_metric_voxel(room_pair):
    query, ref, T_true = room_pair
    results = {}
    assert len(_successes(query, ref, T_true, range(6), results=results)) >= 4
    res = results[0]
    assert res.info["scale"] == {"extent": pytest.approx(res.info["ref_extent"]), "source": "metric",
                                 "voxel": 0.025, "sources": {"voxel": "metric"}}
    assert res.info["mutual_filter"] is True          # "auto": a scene-sized cloud matches mutually
    assert set(res.info["candidates"]["polished"]) <= set(range(res.info["candidates"]["n"]))


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["room", "room_b"])
def test_fpfh_ransac_registers_rooms_on_nearly_every_seed(scene):
    query, ref, T_true = scene_pair(scene)
    assert len(_successes(query, ref, T_true, range(16))) >= 15


@pytest.mark.slow
def test_fpfh_ransac_finds_a_corridor_on_a_good_share_of_seeds():
    """A corridor (two long walls, 8 boxes) is self-similar for FPFH: about 1% of the matches are
    right. fpfh_ransac found it on 9 of 16 seeds, plain Open3D on none."""
    query, ref, T_true = scene_pair("corridor")
    assert len(_successes(query, ref, T_true, range(16))) >= 6


def test_the_candidate_polish_and_auto_mutual_matching_on_an_object():
    q, r = _object_pair()
    res = regtool.register(q, r, method="fpfh_ransac")
    off = regtool.register(q, r, method="fpfh_ransac", local_refine_top=0)
    assert res.info["mutual_filter"] is False and off.info["candidates"]["polished"] == []
    polished = res.info["candidates"]["polished"]
    assert len(polished) <= res.info["candidates"]["n"]
    # a polished candidate replaced its original only where its score rose
    for i in polished:
        assert res.info["candidates"]["scores"][i] > off.info["candidates"]["scores"][i]
    with pytest.raises(InputError, match="mutual_filter"):
        regtool.register(q, r, method="fpfh_ransac", mutual_filter="sometimes")
    with pytest.raises(InputError, match="local_refine_top"):
        regtool.register(q, r, method="fpfh_ransac", local_refine_top=-1)


def test_the_relative_default_on_a_room_says_which_scale_it_used(room_pair):
    query, ref, _ = room_pair
    res = regtool.register(query, ref, method="fpfh_ransac")
    scale = res.info["scale"]
    assert scale["source"] == "relative"
    assert scale["voxel"] == pytest.approx(0.04 * res.info["ref_extent"]) and scale["voxel"] > 0.1
    assert "metric" in scale["note"]


def test_metric_icp_levels_of_refine_equal_to_the_relative_ones_give_the_same_pose():
    from regtool.refine.icp import REFINE_NORMAL_RADIUS_REL, RefineOptions

    q, r = _object_pair()
    default = regtool.register(q, r, method="fpfh_ransac", refine="point_to_plane")
    extent = default.info["ref_extent"]
    levels_m = [(v * extent, d * extent) for v, d in RefineOptions().levels]
    res = regtool.register(q, r, method="fpfh_ransac", refine="point_to_plane",
                           refine_options={"levels_m": levels_m, "normal_radius": REFINE_NORMAL_RADIUS_REL * extent})
    np.testing.assert_allclose(res.transformation, default.transformation, atol=1e-9)
    assert default.info["refine"]["scale"]["source"] == "relative"
    assert res.info["refine"]["scale"]["source"] == "metric"
    assert [lv["voxel"] for lv in res.info["refine"]["levels"]] == pytest.approx([v for v, _ in levels_m])
    with pytest.raises(InputError, match="levels_m"):
        regtool.register(q, r, method="fpfh_ransac", refine="point_to_plane", refine_options={"levels_m": [(0.01, -1)]})
    with pytest.raises(InputError, match="refine_options"):
        regtool.register(q, r, method="fpfh_ransac", refine_options={"levels_m": levels_m})


def test_open3d_reference_takes_a_metric_voxel():
    q, r = _object_pair()
    res = regtool.register(q, r, method="open3d_reference", voxel=0.006)
    assert res.info["voxel"] == pytest.approx(0.006)
    with pytest.raises(InputError, match="voxel"):
        regtool.register(q, r, method="open3d_reference", voxel=-1.0)


def test_cvsi_score_in_metres_equals_its_relative_twin():
    from regtool.data.pairs import generate_pairs

    pair = generate_pairs("view-pairs", 1, seed=0)[0]
    default = regtool.register(pair.query, pair.ref, method="cvsi", pool=None)
    extent = default.info["ref_extent"]
    res = regtool.register(pair.query, pair.ref, method="cvsi", pool=None, score=0.03 * extent)
    np.testing.assert_allclose(res.transformation, default.transformation, atol=1e-9)
    with pytest.raises(InputError, match="score"):
        regtool.register(pair.query, pair.ref, method="cvsi", score=0.0)
