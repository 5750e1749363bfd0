"""Real-reference pairs (regtool.data.real_pairs): two real captures of one object, one the query
and the other the reference. The ground truth is checked against the data itself: mapped by it,
the query's real depth points land on the object's model placed at the reference pose; and
``regtool bench`` reads the folder and reports the viewpoint-gap bins."""
import json
import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

from regtool.data.pair_types import PROTOCOLS
from regtool.data.pairs import load_pairs
from regtool.data.real_pairs import REAL_PAIRS_PROTOCOL, is_real_pair_list, real_reference_pairs
from regtool.errors import InputError
from regtool.geometry.se3 import transform_points
from regtool.preprocess import backproject
from tests._real_data import real_data


@pytest.fixture(scope="module")
def folder():
    return real_data("ycbv_pairs")


@pytest.fixture(scope="module")
def pairs(folder):
    return load_pairs(str(folder))


def test_the_pair_list_is_read_with_the_listed_gaps_and_objects(folder, pairs):
    listed = json.loads((folder / "pairs.json").read_text())["pairs"]
    assert is_real_pair_list(folder) and len(pairs) == len(listed) == 16
    assert all(p.protocol == REAL_PAIRS_PROTOCOL for p in pairs)
    assert REAL_PAIRS_PROTOCOL not in PROTOCOLS      # a report never merges them with a rendered protocol
    assert [p.obj_id for p in pairs] == [e["object"] for e in listed]
    np.testing.assert_allclose([p.rotation_deg for p in pairs], [e["rotation_deg"] for e in listed], atol=0.2)
    assert len(real_reference_pairs(folder, n_pairs=3)) == 3


def test_the_ground_truth_maps_the_query_depth_onto_the_model_at_the_reference_pose(pairs):
    for pair in pairs[::3]:
        q = pair.query
        pts, _ = backproject(q.depth_m, q.K, np.asarray(q.mask, bool) & (q.depth_m > 0))
        in_ref = transform_points(pair.T_ref_from_query, pts)
        model_in_ref = transform_points(pair.T_ref_m2c, pair.model_points)
        dist, _ = cKDTree(model_in_ref).query(in_ref)
        assert np.median(dist) < 0.01 * 1.0 and np.median(dist) < 0.05 * pair.diameter
        wrong, _ = cKDTree(transform_points(pair.T_query_m2c, pair.model_points)).query(in_ref)
        assert np.median(wrong) > 5 * np.median(dist)      # the identity would not fit: the check can fail


def test_bad_pair_lists_are_input_errors(folder, tmp_path):
    assert not is_real_pair_list(real_data("ycbv_000629"))
    with pytest.raises(InputError, match="not a real-reference pair list"):
        real_reference_pairs(real_data("ycbv_000629"))
    bad = tmp_path / "pairs"
    bad.mkdir()
    shutil.copytree(folder / "0001_000001", bad / "0001_000001")
    shutil.copytree(real_data("ycbv_000629") / "models", tmp_path / "ycbv_000629" / "models")   # its mesh paths
    entry = {"object": "006_mustard_bottle", "query": "0001_000001", "reference": "9999_000001"}
    (bad / "pairs.json").write_text(json.dumps({"pairs": [entry]}))
    with pytest.raises(InputError, match="9999_000001"):
        real_reference_pairs(bad)
    entry["reference"], entry["object"] = "0001_000001", "no_such_object"
    (bad / "pairs.json").write_text(json.dumps({"pairs": [entry]}))
    with pytest.raises(InputError, match="no_such_object"):
        real_reference_pairs(bad)


def test_the_default_registers_a_real_pair_with_a_finite_pose_and_a_probability(pairs):
    import regtool

    res = regtool.register(pairs[4].query, pairs[4].ref, seed=0)
    assert res.transformation.shape == (4, 4) and np.isfinite(res.transformation).all()
    R = res.transformation[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert 0.0 <= res.confidence <= 1.0


def test_bench_reads_the_folder_and_reports_the_gap_bins(folder, tmp_path):
    from regtool.eval.bench import BenchSpec, run_bench

    spec = BenchSpec(methods=["fpfh_ransac"], data=str(folder), n_pairs=6, seed=0, gallery_size=0)
    run_bench(str(folder), spec, tmp_path / "bench", progress=False)
    text = (tmp_path / "bench" / "report.md").read_text()
    assert "## Accuracy and confidence per viewpoint gap" in text
    summary = json.loads((tmp_path / "bench" / "summary.json").read_text())
    bins = summary["accuracy"]["fpfh_ransac"]["gap_bins"]
    assert [(b["lo_deg"], b["n"]) for b in bins] == [(0.0, 2), (120.0, 4)]     # 2 mustard 48 deg, 4 boxes 180 deg


def test_an_entry_with_several_references_becomes_a_reference_set_pair():
    from regtool.eval.bench import reference_of
    from regtool.reference import ReferenceSet

    pairs = load_pairs(str(real_data("ycbv_sets")))
    assert len(pairs) == 6 and all(len(p.meta["references"]) == 2 for p in pairs)
    for pair in pairs:
        assert pair.rotation_deg == pytest.approx(min(pair.meta["gaps_deg"]))
        k = pair.meta["nearest_reference"]
        np.testing.assert_array_equal(pair.meta["references"][k][1], pair.T_ref_m2c)
    assert sorted(round(g) for g in pairs[0].meta["gaps_deg"]) == [48, 146]
    assert isinstance(reference_of(pairs[0]), ReferenceSet)
