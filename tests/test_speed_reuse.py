"""What the speed work of issue 38 reuses gives the values it gave when rebuilt each call: the
refinement's level clouds and the fit k-d trees kept on each view, the pool threads kept for the
process, a reference set's query view shared by its references. Values only; timing is measured
by examples/profile_register.py, never asserted here. The side thread's work (the query's backbone
beside a fresh reference's encoding, its geometric encoding beside its backbone with a kept one,
the selection's inputs) gives the results of the same work
on the calling thread; a process forked after the kept threads exist makes its own."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from regtool.geometry.se3 import make_transform, random_rotation
from regtool.pipeline import run
from regtool.preprocess import same_view, view_cache, view_from_point_cloud
from regtool.refine import icp, refine_poses
from regtool.verify import fit
from tests._classical_shapes import asymmetric_mesh, moved_pair


def _views(seed: int = 7):
    rng = np.random.default_rng(seed)
    T = make_transform(random_rotation(rng, 10.0, 10.0), np.array([0.004, -0.003, 0.002]))
    q, r = moved_pair(asymmetric_mesh(), T, rng, n=1500)
    starts = np.stack([T, make_transform(random_rotation(rng, 5.0, 5.0), np.zeros(3)) @ T])
    return view_from_point_cloud(q, "query"), view_from_point_cloud(r, "ref"), starts


@pytest.mark.parametrize("method", ["point_to_plane", "gicp"])
def test_refinement_on_kept_level_clouds_equals_rebuilt_ones(method, monkeypatch):
    qv, rv, starts = _views()
    kept_first, _ = refine_poses(qv, rv, starts, method)
    keys = [k for k in view_cache(rv).keys() if k[0] == "refine_level_cloud"]
    assert keys and any(k[0] == "refine_level_cloud" for k in view_cache(qv).keys())
    kept_again, _ = refine_poses(qv, rv, starts, method)          # from the clouds kept on the views
    monkeypatch.setattr(icp, "CACHE_LEVEL_CLOUDS", False)
    qv2, rv2, _ = _views()
    rebuilt, _ = refine_poses(qv2, rv2, starts, method)
    assert not view_cache(rv2).keys()
    np.testing.assert_array_equal(kept_first, kept_again)
    np.testing.assert_array_equal(kept_first, rebuilt)



@pytest.mark.parametrize("method", ["point_to_plane", "gicp"])
def test_poses_refined_on_two_threads_equal_those_refined_one_after_another(method, monkeypatch):
    qv, rv, starts = _views(5)
    rng = np.random.default_rng(5)
    starts = np.concatenate([starts, [make_transform(random_rotation(rng, 20.0, 20.0), np.zeros(3)) @ starts[0]
                                      for _ in range(3)]])
    shared, shared_infos = refine_poses(qv, rv, starts, method)
    monkeypatch.setattr(icp, "POSES_ON_TWO_THREADS", False)
    alone, alone_infos = refine_poses(qv, rv, starts, method)
    np.testing.assert_array_equal(shared, alone)
    assert shared_infos == alone_infos


def test_map_with_helper_keeps_the_order_raises_and_runs_alone_when_its_helper_is_busy():
    from regtool._threads import kept_executor, map_with_helper

    names = []

    def square(x):
        names.append(threading.current_thread().name)
        return x * x

    assert map_with_helper(square, list(range(40)), "regtool-test") == [x * x for x in range(40)]
    with pytest.raises(ZeroDivisionError):
        map_with_helper(lambda x: 1 / x, [1, 0, 2], "regtool-test")
    release = threading.Event()
    blocker = kept_executor("regtool-test", 1).submit(release.wait, 30)     # the helper busy elsewhere
    names.clear()
    try:
        assert map_with_helper(square, [1, 2, 3], "regtool-test") == [1, 4, 9]
        assert set(names) == {threading.current_thread().name} and not blocker.done()
    finally:
        release.set()
    assert blocker.result()

def test_fit_scores_on_kept_trees_equal_rebuilt_ones(monkeypatch):
    qv, rv, starts = _views(3)
    kept = fit.FitScorer(qv, rv, 0.002)
    again = fit.FitScorer(qv, rv, 0.004)            # another threshold: the same clouds and trees
    assert again.tree is kept.tree and again.query_tree is kept.query_tree
    monkeypatch.setattr(fit, "CACHE_VOXEL_TREES", False)
    rebuilt = fit.FitScorer(qv, rv, 0.002)
    assert rebuilt.tree is not kept.tree
    for a, b in ((kept.fitness_many(starts), rebuilt.fitness_many(starts)),
                 (kept.coverage_many(starts), rebuilt.coverage_many(starts)),
                 (kept(starts[0]), rebuilt(starts[0]))):
        np.testing.assert_array_equal(a, b)


def test_the_kept_pool_threads_are_reused_and_each_call_waits_for_its_own_tasks():
    done = []
    with run._pool_executor(2) as first:
        first.submit(lambda: (threading.Event().wait(0.05), done.append("a")))
    assert done == ["a"]             # the block ended only once its task had
    with run._pool_executor(2) as second:
        names = [second.submit(lambda: threading.current_thread().name).result() for _ in range(2)]
    assert first.executor is second.executor and all(n.startswith("regtool-pool") for n in names)
    with pytest.raises(ZeroDivisionError):      # an error in the block still waits for the tasks
        with run._pool_executor(2) as third:
            third.submit(lambda: (threading.Event().wait(0.05), done.append("b")))
            1 / 0
    assert done == ["a", "b"]


def test_equal_prepared_views_are_the_same_view_and_a_changed_one_is_not():
    qv, rv, _ = _views(5)
    copy = view_from_point_cloud(qv.point_cloud(), "query")
    assert same_view(qv, copy) and not same_view(qv, rv)
    moved = view_from_point_cloud(qv.point_cloud().translate((0.0, 0.0, 1e-6)), "query")
    assert not same_view(qv, moved)


def test_a_set_prepares_the_query_once_where_its_views_agree_and_gives_the_same_poses(monkeypatch):
    import regtool
    import regtool.api
    from regtool.data.pairs import load_pairs
    from regtool.models.backbone import FrozenBackbone
    from tests._real_data import real_data

    pair = load_pairs(real_data("ycbv_pairs"))[4]
    # one capture twice, the second in a turned object frame: the query's two views agree
    turn = make_transform(random_rotation(np.random.default_rng(2), 30.0, 30.0), np.array([0.01, 0.0, 0.0]))
    poses = [pair.T_ref_m2c, pair.T_ref_m2c @ turn]
    crops = []
    stage_maps = FrozenBackbone.stage_maps
    monkeypatch.setattr(FrozenBackbone, "stage_maps", lambda self, x: (crops.append(x.shape), stage_maps(self, x))[1])

    def run():
        crops.clear()
        refs = regtool.prepare_reference([pair.ref, pair.ref], poses=poses)
        return regtool.register(pair.query, refs, seed=0), len(crops)

    shared, shared_crops = run()
    monkeypatch.setattr(regtool.api, "SHARE_QUERY_VIEWS", False)
    apart, apart_crops = run()
    assert (shared_crops, apart_crops) == (3, 4)        # each reference's crop, the query's once / twice
    np.testing.assert_array_equal(shared.object_pose, apart.object_pose)
    assert shared.confidence == apart.confidence


def test_the_side_thread_builds_the_query_backbone_and_the_selection_inputs_and_changes_no_result(monkeypatch):
    import regtool
    from regtool.backends.cvsi import CVSIRegistrar
    from regtool.data.pairs import load_pairs
    from regtool.models.backbone import FrozenBackbone
    from regtool.models.model import CVSIRegistrationModel
    from regtool.pipeline.selection import SelectionStage

    pair = load_pairs("data_samples")[0]
    threads = {"backbone": [], "prepare": [], "geometry": []}
    side_started, geometry_started, waiting_for_side = threading.Event(), threading.Event(), threading.Event()
    stage_maps, prepare, encode = FrozenBackbone.stage_maps, SelectionStage.prepare, CVSIRegistrar.encode_reference
    geometry, kept_geometry = CVSIRegistrationModel.query_geometry, CVSIRegistrar.query_geometry

    def stage_maps_noted(self, x):
        threads["backbone"].append(threading.current_thread().name)
        if threading.current_thread().name.startswith("regtool-side"):
            side_started.set()
        return stage_maps(self, x)

    def geometry_noted(self, points, radius):         # the build, under the view's key lock
        threads["geometry"].append(threading.current_thread().name)
        if threading.current_thread().name.startswith("regtool-side"):
            geometry_started.set()
        return geometry(self, points, radius)

    def kept_geometry_after_the_side_started(self, view, radius, seed):   # as encode_... below
        if waiting_for_side.is_set() and not threading.current_thread().name.startswith("regtool-side"):
            geometry_started.wait(timeout=20)
        return kept_geometry(self, view, radius, seed)

    def encode_after_the_side_started(self, ref, seed=0):   # so that the side thread is not late on a busy machine
        side_started.wait(timeout=20)
        return encode(self, ref, seed)

    monkeypatch.setattr(FrozenBackbone, "stage_maps", stage_maps_noted)
    monkeypatch.setattr(CVSIRegistrationModel, "query_geometry", geometry_noted)
    monkeypatch.setattr(CVSIRegistrar, "query_geometry", kept_geometry_after_the_side_started)
    monkeypatch.setattr(CVSIRegistrar, "encode_reference", encode_after_the_side_started)
    monkeypatch.setattr(SelectionStage, "prepare", lambda self: (
        threads["prepare"].append(threading.current_thread().name), prepare(self))[1])
    monkeypatch.setattr(run, "available_cores", lambda: 2)          # the side work needs a second core

    def on_side(kind):
        return [name.startswith("regtool-side") for name in threads[kind]]

    def clear():
        geometry_started.clear()
        for kind in threads:
            threads[kind].clear()

    beside = regtool.register(pair.query, pair.ref, seed=0, pool=None)
    assert on_side("backbone") == [True, False] and on_side("prepare") == [True]   # the query's crop, the reference's
    assert on_side("geometry") == [False]
    cached = regtool.prepare_reference(pair.ref)
    regtool.register(pair.query, cached, seed=0, pool=None)          # fills the reference's encoding
    clear()
    waiting_for_side.set()
    cached_beside = regtool.register(pair.query, cached, seed=0, pool=None)
    waiting_for_side.clear()
    # no reference to encode beside it: the query's backbone stays on the calling thread
    assert on_side("backbone") == [False] and on_side("prepare") == [True] and on_side("geometry") == [True]
    monkeypatch.setattr(run, "SIDE_WORK", False)
    side_started.set()
    clear()
    after = regtool.register(pair.query, pair.ref, seed=0, pool=None)
    assert on_side("backbone") == [False, False] and not threads["prepare"] and on_side("geometry") == [False]
    cached_after = regtool.register(pair.query, cached, seed=0, pool=None)
    for a, b in ((beside, after), (cached_beside, cached_after)):
        np.testing.assert_array_equal(a.transformation, b.transformation)
        assert a.confidence == b.confidence


def _register_in_child(pair, results):
    import regtool

    res = regtool.register(pair.query, pair.ref, seed=0, stop_above=None)   # the pool and the side thread
    results.put(float(res.confidence))


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_a_forked_child_makes_its_own_kept_threads_instead_of_hanging():
    import multiprocessing

    import regtool
    from regtool.data.pairs import load_pairs

    pair = load_pairs("data_samples")[0]
    parent = regtool.register(pair.query, pair.ref, seed=0, stop_above=None)   # the kept threads exist now
    ctx = multiprocessing.get_context("fork")
    results = ctx.Queue()
    child = ctx.Process(target=_register_in_child, args=(pair, results))
    child.start()
    child.join(120)
    hung = child.is_alive()
    if hung:
        child.kill()
    assert not hung and child.exitcode == 0
    assert results.get(timeout=5) == float(parent.confidence)


def test_a_cached_reference_keeps_no_more_per_query_after_many_queries():
    """What a Reference's view keeps does not grow with the queries it meets: the swapped pass
    (the reference as the model's query) builds its geometric encoding without keeping it there."""
    import regtool
    from regtool.data.pairs import load_pairs

    pairs = load_pairs("data_samples")[:2]
    reference = regtool.prepare_reference(pairs[0].ref)
    counts = []
    for pair in pairs:           # other queries against the same reference; the pool and the swapped pass run
        res = regtool.register(pair.query, reference, seed=0, stop_above=None, pool="fpfh_fgr")
        assert res.info.get("pool_run")
        counts.append(len(reference.cache_keys()))
    assert counts[1] == counts[0]


def test_a_set_encodes_the_query_once_for_the_swapped_passes_of_all_its_references(monkeypatch):
    """The swapped pass encodes the query as the model's reference: one encoding, kept on the
    query's view, serves every reference of a set (the same poses as with the query prepared
    per reference, where each reference's swapped pass encodes its own copy)."""
    import regtool
    import regtool.api
    from regtool.backends.cvsi import CVSIRegistrar
    from regtool.data.pairs import load_pairs

    pair = load_pairs("data_samples")[0]
    turn = make_transform(random_rotation(np.random.default_rng(3), 30.0, 30.0), np.array([0.0, 0.01, 0.0]))
    refs = regtool.prepare_reference([pair.ref, pair.ref], poses=[pair.T_ref_m2c, pair.T_ref_m2c @ turn],
                                     stop_above=None)
    encoded = []
    encode = CVSIRegistrar.encode_reference
    monkeypatch.setattr(CVSIRegistrar, "encode_reference",
                        lambda self, ref, seed=0: (encoded.append(ref), encode(self, ref, seed))[1])

    def run():
        res = regtool.register(pair.query, refs, seed=0, stop_above=None, pool="fpfh_fgr")
        assert res.info["references_run"] == 2
        return res

    run()                           # both references encoded and cached
    encoded.clear()
    shared = run()
    shared_builds = len(encoded)
    encoded.clear()
    monkeypatch.setattr(regtool.api, "SHARE_QUERY_VIEWS", False)
    apart = run()
    assert (shared_builds, len(encoded)) == (1, 2)      # the query's encoding for the swapped passes
    np.testing.assert_array_equal(shared.object_pose, apart.object_pose)
    assert shared.confidence == apart.confidence
