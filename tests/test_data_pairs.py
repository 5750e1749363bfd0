"""Pairs, protocols, samplers, the view cache and the torch Dataset."""
import numpy as np
import pytest

from regtool._o3d import o3d
from regtool.data.masks import challenging_dilation, mild_mask_noise
from regtool.data.objects import VALIDATION_SEED_OFFSET
from regtool.data.pairs import (Pair, get_protocol, load_pairs, object_pool, render_pair,
                                sample_rotation_pair)
from regtool.data.scene import SceneConfig
from regtool.data.sensor import SensorConfig
from regtool.data.symmetry import symmetry_transforms
from regtool.errors import InputError
from regtool.geometry import invert_transform, transform_points
from regtool.preprocess import backproject

SMALL = SceneConfig(width=320, height=240)


@pytest.fixture(scope="module")
def pools():
    return object_pool("val", range(3)), object_pool("val", range(3, 6), detect_symmetry=False)


def _pair(pools, index=0, protocol="view-pairs", seed=0, clean=False):
    targets, distractors = pools
    sensor = SensorConfig.clean() if clean else SensorConfig()
    return render_pair(index, protocol, targets, distractors, seed, SMALL, sensor, write_meshes=False)


def test_gt_relative_pose_maps_query_model_points_onto_reference_model_points(pools):
    p = _pair(pools)
    pts_query_cam = transform_points(p.T_query_m2c, p.model_points)
    pts_ref_cam = transform_points(p.T_ref_m2c, p.model_points)
    np.testing.assert_allclose(transform_points(p.T_ref_from_query, pts_query_cam), pts_ref_cam, atol=1e-9)
    np.testing.assert_allclose(p.T_ref_from_query, p.T_ref_m2c @ invert_transform(p.T_query_m2c))


def test_query_depth_moved_by_gt_pose_lies_on_the_object_in_the_reference_frame(pools):
    p = _pair(pools, index=1, clean=True)
    asset = pools[0][1]
    pts_q, _ = backproject(p.query.depth_m, p.query.K, p.query_visib_mask & (p.query.depth_m > 0))
    pts_in_ref = transform_points(p.T_ref_from_query, pts_q)
    verts_ref = asset.transformed_vertices(p.T_ref_m2c)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts_ref.astype(np.float32)), o3d.core.Tensor(asset.triangles.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(pts_in_ref.astype(np.float32))).numpy()
    assert dist.max() < 1e-4


def test_pair_fields_follow_the_interface(pools):
    p = _pair(pools)
    assert isinstance(p, Pair) and p.protocol == "view-pairs"
    assert p.T_query_m2c.shape == (4, 4) and p.model_points.shape[1] == 3 and 1000 <= len(p.model_points) <= 3000
    assert p.symmetries.ndim == 3 and np.allclose(p.symmetries[0], np.eye(4))
    assert p.query_visib_mask.shape == p.query.depth.shape and p.query_visib_mask.dtype == bool
    assert p.query.depth.dtype == np.uint16 and p.query.depth_scale == 0.001
    assert p.diameter == pytest.approx(pools[0][0].diameter)
    assert 0 <= p.rotation_deg <= 90


def test_query_and_reference_come_from_different_scenes(pools):
    p = _pair(pools, index=2)
    assert not np.allclose(p.T_query_m2c[:3, 3], p.T_ref_m2c[:3, 3])
    assert not np.allclose(p.query.K, p.ref.K)


def test_same_seed_gives_the_same_pair_and_another_seed_another(pools):
    a, b = _pair(pools, seed=4), _pair(pools, seed=4)
    np.testing.assert_array_equal(a.query.rgb, b.query.rgb)
    np.testing.assert_array_equal(a.ref.depth, b.ref.depth)
    np.testing.assert_array_equal(a.query.mask, b.query.mask)
    np.testing.assert_array_equal(a.T_ref_from_query, b.T_ref_from_query)
    c = _pair(pools, seed=5)
    assert not np.allclose(a.T_ref_from_query, c.T_ref_from_query)


def test_challenging_pairs_have_60_to_90_degrees_and_dilated_query_masks(pools):
    for i in range(2):
        p = _pair(pools, index=i, protocol="challenging")
        assert 60.0 <= p.rotation_deg <= 90.0
        assert np.all(p.query.mask[p.query_visib_mask])
        assert p.query.mask.sum() > p.query_visib_mask.sum()
        assert p.meta["dilation_radius_px"] > 0


def test_challenging_rotation_sampler_stays_in_60_to_90_degrees_with_symmetries():
    rng = np.random.default_rng(0)
    syms = symmetry_transforms([np.diag([1.0, -1, -1, 1])], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    angles = [sample_rotation_pair(rng, syms, get_protocol("challenging").angle_range)[2] for _ in range(30)]
    assert min(angles) >= 60 and max(angles) <= 90


def test_view_pair_sampler_covers_every_10_degree_bin_uniformly():
    rng = np.random.default_rng(1)
    eye = np.eye(4)[None]
    angles = np.array([sample_rotation_pair(rng, eye, (0, 90))[2] for _ in range(450)])
    counts = np.histogram(angles, bins=np.arange(0, 91, 10))[0]
    assert counts.min() > 25 and counts.max() < 80  # 50 expected per bin


def test_dilation_radius_scales_with_sqrt_of_mask_area():
    small = np.zeros((400, 400), bool)
    small[190:210, 190:210] = True
    big = np.zeros((400, 400), bool)
    big[150:250, 150:250] = True
    _, r_small = challenging_dilation(small, np.random.default_rng(0))
    _, r_big = challenging_dilation(big, np.random.default_rng(0))
    assert r_big == pytest.approx(5 * r_small)
    noisy = mild_mask_noise(big, np.random.default_rng(0))
    iou = (noisy & big).sum() / (noisy | big).sum()
    assert 0.8 < iou < 1.0


def test_first_frame_pairs_share_one_reference_per_object(pools):
    a = _pair(pools, index=0, protocol="first-frame")
    b = _pair(pools, index=3, protocol="first-frame")  # same object (3 targets), other query
    np.testing.assert_array_equal(a.T_ref_m2c, b.T_ref_m2c)
    np.testing.assert_array_equal(a.ref.rgb, b.ref.rgb)
    assert not np.allclose(a.T_query_m2c, b.T_query_m2c)


def test_load_pairs_by_protocol_name_uses_validation_objects():
    pairs = load_pairs("view-pairs", n_pairs=2, seed=0)
    assert len(pairs) == 2
    for p in pairs:
        assert int(p.obj_id.split("_")[1]) >= VALIDATION_SEED_OFFSET
        assert p.mesh_path is not None and p.mesh_path.endswith(".ply")


def test_load_pairs_rejects_unknown_sources():
    with pytest.raises(InputError, match="protocol"):
        load_pairs("no-such-protocol-or-dir")


def test_view_cache_draws_pairs_per_rotation_bin_and_round_trips(tmp_path, pools):
    from regtool.data.view_cache import ObjectViewCache

    cache = ObjectViewCache.render(pools[0][0], n_views=9, seed=0, distractor_pool=pools[1], scene_cfg=SMALL)
    rng = np.random.default_rng(0)
    for _ in range(10):
        i, j, ang = cache.draw(rng, (60, 90))
        assert i != j and 60 <= ang <= 90
    cache.save(tmp_path / "c.npz")
    again = ObjectViewCache.load(tmp_path / "c.npz", pools[0][0])
    np.testing.assert_array_equal(again.views[3].rgb, cache.views[3].rgb)
    np.testing.assert_allclose(again.angles, cache.angles)


def test_dataset_items_are_reproducible_per_index_regardless_of_worker(tmp_path):
    from regtool.data.dataset import RenderedPairDataset, collate_pairs

    kw = dict(split="train", n_objects=2, length=8, views_per_object=6, scene_cfg=SMALL,
              cache_dir=str(tmp_path), n_distractor_objects=2)
    ds = RenderedPairDataset(**kw)
    item = ds[3]
    again = RenderedPairDataset(**kw)[3]  # another process would rebuild it like this
    np.testing.assert_array_equal(item["query_rgb"], again["query_rgb"])
    np.testing.assert_array_equal(item["T_ref_from_query"], again["T_ref_from_query"])
    assert item["query_depth"].dtype == np.float32
    np.testing.assert_allclose(item["T_ref_from_query"], item["T_ref_m2c"] @ np.linalg.inv(item["T_query_m2c"]))
    assert int(item["obj_id"].split("_")[1]) < VALIDATION_SEED_OFFSET
    batch = collate_pairs([ds[0], ds[1]])
    assert tuple(batch["T_ref_from_query"].shape) == (2, 4, 4)
    ds.set_epoch(1)
    assert not np.array_equal(ds[3]["query_rgb"], item["query_rgb"])  # another epoch, another draw


def test_real_like_query_mask_bleeds_onto_background_and_its_depth_is_sensor_like(pools):
    pair = _pair(pools, index=1, protocol="real-like")
    visib = pair.query_visib_mask
    assert 1 <= pair.meta["bleed_px"] <= 3
    assert (pair.query.mask & ~visib).sum() > 0 and (visib & ~pair.query.mask).sum() == 0
    clean = _pair(pools, index=1, protocol="real-like", clean=True)   # the reference honours the caller's sensor
    assert clean.ref.depth.dtype == np.float32 and pair.query.depth.dtype == np.uint16


def test_protocol_seeds_do_not_move_when_a_protocol_is_added():
    from regtool.data.pairs import _protocol_code

    assert [_protocol_code(p) for p in ("challenging", "first-frame", "mild", "view-pairs")] == [0, 1, 2, 3]
