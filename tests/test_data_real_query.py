"""Real-query pairs (regtool.data.real_query): the real frame as the query, a reference rendered
from the object's mesh at a known relative rotation. The ground truth is checked against the
data itself: the mesh rendered at the query pose covers the real mask and meets the real depth;
rendered at the reference pose it meets the reference's (noisy) depth."""
import shutil

import numpy as np
import pytest

from regtool.data.mesh_sources import load_mesh
from regtool.data.pairs import load_pairs
from regtool.data.real_query import ANGLE_RANGE_DEG, REAL_QUERY_PROTOCOL, real_query_pairs
from regtool.data.render import render_depth
from regtool.geometry.se3 import rotation_angle_deg

from tests._real_data import real_data


@pytest.fixture(scope="module")
def frame_dir():
    return real_data("ycbv_000629")


@pytest.fixture(scope="module")
def pairs(frame_dir):
    return real_query_pairs(frame_dir, n_pairs=4, seed=0)


def _depth_m(obs):
    return np.asarray(obs.depth, dtype=np.float64) * obs.depth_scale


def test_pairs_alternate_objects_and_are_a_function_of_the_seed(frame_dir, pairs):
    assert [p.obj_id for p in pairs] == ["003_cracker_box", "006_mustard_bottle"] * 2
    assert all(p.protocol == REAL_QUERY_PROTOCOL for p in pairs)
    assert all(ANGLE_RANGE_DEG[0] <= p.rotation_deg <= ANGLE_RANGE_DEG[1] for p in pairs)
    again = real_query_pairs(frame_dir, n_pairs=2, seed=0)
    np.testing.assert_array_equal(again[1].ref.depth, pairs[1].ref.depth)
    other = real_query_pairs(frame_dir, n_pairs=2, seed=1)
    assert other[0].rotation_deg != pairs[0].rotation_deg
    assert len(real_query_pairs(frame_dir, seed=0, rotations_per_object=3)) == 6


def test_the_query_is_the_real_frame_and_its_pose_fits_the_real_depth(pairs):
    for pair in pairs[:2]:
        mask = np.asarray(pair.query.mask).astype(bool)
        mesh = load_mesh(pair.mesh_path, units="m")
        rendered = render_depth(mesh, pair.T_query_m2c, pair.query.K, pair.query.width, pair.query.height)
        assert (rendered[mask] > 0).mean() > 0.97          # the visible mask lies in the silhouette
        real = _depth_m(pair.query)
        both = mask & (real > 0) & (rendered > 0)
        assert np.median(np.abs(real[both] - rendered[both])) < 0.01


def test_the_reference_is_rendered_at_its_pose_and_the_relative_rotation_is_as_drawn(pairs):
    for pair in pairs[:2]:
        mask = np.asarray(pair.ref.mask).astype(bool)
        mesh = load_mesh(pair.mesh_path, units="m")
        rendered = render_depth(mesh, pair.T_ref_m2c, pair.ref.K, pair.ref.width, pair.ref.height)
        depth = _depth_m(pair.ref)
        both = mask & (depth > 0)
        assert both.sum() > 300 and (rendered[both] > 0).mean() > 0.97
        assert np.median(np.abs(depth[both] - rendered[both])) < 0.005
        assert rotation_angle_deg(pair.T_ref_from_query) == pytest.approx(pair.rotation_deg, abs=1e-6)


def test_load_pairs_builds_real_queries_where_the_frame_has_meshes(frame_dir, tmp_path):
    assert load_pairs(str(frame_dir), n_pairs=1)[0].protocol == REAL_QUERY_PROTOCOL
    no_mesh = tmp_path / "ycbv_000001"
    shutil.copytree(real_data("ycbv_000001"), no_mesh, ignore=shutil.ignore_patterns("*.ply"))
    assert load_pairs(str(no_mesh), n_pairs=1)[0].protocol == "real-frame"   # the same frame, no mesh


def test_bench_data_takes_several_sources_separated_by_commas(frame_dir):
    from regtool.eval.bench import _load_pairs

    pairs = _load_pairs(f"{frame_dir},{real_data('ycbv_000001')}", 2, seed=0)
    assert [p.meta["frame"] for p in pairs] == ["ycbv_000629"] * 2 + ["ycbv_000001"] * 2
    assert len({p.pair_id for p in pairs}) == 4
