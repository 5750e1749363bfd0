"""regtool.prepare_reference / Reference / register_many: the reference's work done once, same results."""
import numpy as np
import pytest

import regtool
from regtool.backends.registry import BUILTIN_BACKENDS
from regtool.reference import is_cached_view, reference_cached

# Open3D's own multi-threaded RANSAC is not reproducible even with its seed (documented in the
# backend): those two baselines are checked on their inputs, not their poses.
NOT_DETERMINISTIC = {"open3d_reference", "open3d_reference_icp"}


@pytest.fixture(scope="module")
def pairs():
    from regtool.data.pairs import generate_pairs

    return generate_pairs("view-pairs", 2, seed=0)


# Open3D's multi-threaded ICP sums in a varying order: two register() calls on the same
# Observations can already differ by ~1e-15 (ppf_icp; icp after other tests have run), so there
# the poses agree to 1e-9.
LAST_BITS = {"ppf_icp", "icp"}


def _same_result(a, b):
    if a.method in LAST_BITS:
        np.testing.assert_allclose(a.transformation, b.transformation, rtol=0, atol=1e-9)
        assert abs(a.confidence - b.confidence) < 1e-6 and abs(a.fitness - b.fitness) < 1e-6
        return
    assert np.array_equal(a.transformation, b.transformation)
    assert a.method == b.method and a.confidence == b.confidence
    assert a.fitness == b.fitness and a.inlier_rmse == b.inlier_rmse
    assert np.array_equal(a.correspondences, b.correspondences)
    assert np.array_equal(a.query_points, b.query_points) and np.array_equal(a.ref_points, b.ref_points)


# the built-in methods (regtool.methods() at collection time would also list the backends that
# other test modules register when they are imported)
BUILTIN = sorted(set(BUILTIN_BACKENDS) - NOT_DETERMINISTIC)


@pytest.mark.parametrize("method", BUILTIN)
def test_register_with_a_reference_gives_the_observation_result_for_every_method(method, pairs):
    pair = pairs[0]
    fresh = regtool.register(pair.query, pair.ref, method=method)
    ref = regtool.prepare_reference(pair.ref)
    cold = regtool.register(pair.query, ref, method=method)    # fills the cache
    warm = regtool.register(pair.query, ref, method=method)    # reuses it
    _same_result(fresh, cold)
    _same_result(fresh, warm)
    assert ref.cache_keys() or method == "icp"   # every other backend caches reference-side work


@pytest.mark.parametrize("method", sorted(NOT_DETERMINISTIC))
def test_open3d_reference_baselines_accept_a_reference_and_see_the_same_clouds(method, pairs):
    pair = pairs[0]
    ref = regtool.prepare_reference(pair.ref)
    a = regtool.register(pair.query, pair.ref, method=method)
    b = regtool.register(pair.query, ref, method=method)
    assert a.transformation.shape == b.transformation.shape == (4, 4)
    # the same downsampled reference cloud both times (the pose itself is Open3D's to vary)
    assert np.array_equal(a.ref_points, b.ref_points) and np.array_equal(a.query_points, b.query_points)


def test_register_many_equals_one_register_per_query_in_order(pairs):
    queries = [pairs[0].query, pairs[1].query, pairs[0].query]
    ref = regtool.prepare_reference(pairs[0].ref)
    many = regtool.register_many(queries, ref, method="ppf")
    assert len(many) == 3
    for q, res in zip(queries, many):
        _same_result(regtool.register(q, pairs[0].ref, method="ppf"), res)
    _same_result(many[0], many[2])
    # an Observation is prepared once inside
    _same_result(regtool.register_many(queries[:1], pairs[0].ref, method="ppf")[0], many[0])


def test_cvsi_reuses_the_reference_encoding_and_reports_no_reference_stages(pairs):
    pair = pairs[1]
    ref = regtool.prepare_reference(pair.ref)
    first = regtool.register(pair.query, ref, stop_above=None)   # the pool always runs
    second = regtool.register(pair.query, ref, stop_above=None)
    _same_result(first, second)
    keys = [k[1][0] for k in ref.cache_keys()]
    assert keys.count("cvsi_encoding") == 1 and "ppf_model" in keys and "vfm_features" in keys
    assert second.timings["encode_ref"] == 0.0 and first.timings["encode_ref"] > 0.0


def test_cvsi_pool_threads_and_workers_do_not_change_the_result(pairs):
    pair = pairs[0]
    one = regtool.register(pair.query, pair.ref, workers=1, stop_above=None)
    two = regtool.register(pair.query, pair.ref, workers=2, stop_above=None)
    _same_result(one, two)
    assert one.info["pool_run"] and set(one.info["selection_candidates"]) >= {"vfm_fpfh", "ppf"}


def test_cvsi_early_stop_at_zero_returns_the_learned_only_selection(pairs):
    pair = pairs[0]
    stopped = regtool.register(pair.query, pair.ref, stop_above=0.0)
    learned_only = regtool.register(pair.query, pair.ref, pool=None)
    assert stopped.info["pool_run"] is False
    np.testing.assert_array_equal(stopped.transformation, learned_only.transformation)
    assert "pool_ppf" not in stopped.timings


def test_early_stop_and_thread_options_are_validated(pairs):
    pair = pairs[0]
    for bad in ({"stop_above": 1.5}, {"workers": 0}, {"num_threads": -1}, {"workers": 1.5}):
        with pytest.raises(regtool.InputError):
            regtool.register(pair.query, pair.ref, **bad)


def test_reference_views_are_cached_per_preprocessing_options(pairs):
    ref = regtool.prepare_reference(pairs[0].ref)
    a, b = ref.view(), ref.view({})
    assert a is b and is_cached_view(a)
    c = ref.view({"erosion_px": 0})
    assert c is not a and len(c.points) > len(a.points)
    calls = []
    assert reference_cached(a, "k", lambda: calls.append(1) or 7) == 7
    assert reference_cached(a, "k", lambda: calls.append(1) or 8) == 7 and calls == [1]
    # a view outside any Reference builds every time
    assert not is_cached_view(pairs[0].ref) and reference_cached(object(), "k", lambda: 9) == 9


def test_result_point_arrays_are_copies_not_the_shared_cache(pairs):
    pair = pairs[0]
    ref = regtool.prepare_reference(pair.ref)
    first = regtool.register(pair.query, ref, method="fpfh_ransac")
    first.ref_points[:] = 0.0
    _same_result(regtool.register(pair.query, pair.ref, method="fpfh_ransac"),
                 regtool.register(pair.query, ref, method="fpfh_ransac"))


def test_point_cloud_references_work_for_geometry_methods(pairs):
    from regtool._o3d import o3d
    from regtool.preprocess import prepare_pair

    q_view, r_view = prepare_pair(pairs[0].query, pairs[0].ref)
    q = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q_view.points))
    r = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(r_view.points))
    ref = regtool.prepare_reference(r)
    _same_result(regtool.register(q, r, method="fpfh_ransac"), regtool.register(q, ref, method="fpfh_ransac"))
    with pytest.raises(regtool.InputError):
        regtool.register(pairs[0].query, ref, method="fpfh_ransac")   # a mix of Observation and cloud


def test_bad_references_raise_input_errors(pairs):
    with pytest.raises(regtool.InputError):
        regtool.prepare_reference("ref.png")
    with pytest.raises(regtool.InputError):
        regtool.register_many(pairs[0].query, pairs[0].ref)      # not a list of queries
    ref = regtool.prepare_reference(pairs[0].ref)
    assert regtool.prepare_reference(ref) is ref


def test_load_time_is_reported_apart_from_the_pair_time(pairs):
    res = regtool.register(pairs[0].query, pairs[0].ref, method="icp")
    assert "load" in res.timings and res.timings["load"] >= 0.0
    assert res.timings["total"] >= res.timings["estimate"]
