"""Reference-set pairs (regtool.data.reference_sets): the references' directions, the cameras
looking from them, the nearest-reference gap, and regtool bench's ref-set-K source."""
import numpy as np
import pytest

from regtool.data.reference_sets import (SET_SIZES, parse_source, reference_set_pairs, rotation_looking_from,
                                         set_directions)
from regtool.data.symmetry import symmetry_reduced_angle_deg
from regtool.errors import InputError
from tests._examples import load_example


def test_the_set_directions_are_spread_evenly():
    for K in SET_SIZES:
        d = set_directions(K)
        assert d.shape == (K, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert set_directions(2)[0] @ set_directions(2)[1] == pytest.approx(-1.0)             # opposite
    cosines = set_directions(4) @ set_directions(4).T
    np.testing.assert_allclose(cosines[~np.eye(4, dtype=bool)], -1.0 / 3.0)                  # a tetrahedron
    with pytest.raises(InputError):
        set_directions(3)


def test_a_camera_looking_from_a_direction_sees_the_object_centre_ahead_of_it():
    rng = np.random.default_rng(0)
    for _ in range(5):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        R = rotation_looking_from(d, rng.uniform(0, 2 * np.pi))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ d, [0.0, 0.0, -1.0], atol=1e-12)    # the camera is at +d: centre at +z


def test_pairs_carry_every_reference_and_the_gap_to_the_nearest():
    pairs = reference_set_pairs(2, 2, seed=0, n_objects=2)
    again = reference_set_pairs(2, 1, seed=0, n_objects=2)
    np.testing.assert_array_equal(again[0].query.depth, pairs[0].query.depth)
    for pair in pairs:
        refs = pair.meta["references"]
        assert len(refs) == 2 and pair.protocol == "ref-set-2"
        gaps = [symmetry_reduced_angle_deg(pair.T_query_m2c, T, pair.symmetries) for _, T in refs]
        assert pair.rotation_deg == pytest.approx(min(gaps))
        k = pair.meta["nearest_reference"]
        assert refs[k][0] is pair.ref and np.array_equal(refs[k][1], pair.T_ref_m2c)
        angle = symmetry_reduced_angle_deg(refs[0][1], refs[1][1], pair.symmetries)
        assert angle > 90.0          # opposite cameras, up to the rolls and the object's symmetries


def test_bench_sources_name_a_set_size():
    assert parse_source("ref-set-4") == 4 and parse_source("view-pairs") is None
    with pytest.raises(InputError, match="ref-set"):
        parse_source("ref-set-3")


def test_the_study_plots_ar_per_gap_bin_from_bench_reports(tmp_path):
    import json

    study = load_example("reference_set_study")
    folders = []
    for K in (1, 2):
        folder = tmp_path / f"k{K}"
        folder.mkdir()
        bins = [{"lo_deg": 0.0, "hi_deg": 60.0, "n": 3, "AR": 0.9}, {"lo_deg": 120.0, "hi_deg": 180.0, "n": 2, "AR": 0.2 * K}]
        (folder / "summary.json").write_text(json.dumps({"groups": [f"ref-set-{K}"],
                                                         "accuracy": {"cvsi": {"gap_bins": bins}}}))
        folders.append(str(folder))
    out = study.plot(folders, str(tmp_path / "fig.png"))
    assert out.is_file() and out.stat().st_size > 1000


def test_reference_set_pairs_can_start_at_a_later_object_of_the_split():
    from regtool.data.pairs import object_pool
    from regtool.data.reference_sets import reference_set_pairs

    later = reference_set_pairs(2, 2, seed=0, first_object=3, n_objects=2)
    assert [p.obj_id for p in later] == [object_pool("val", [3])[0].obj_id, object_pool("val", [4])[0].obj_id]
    assert later[0].obj_id != reference_set_pairs(2, 1, seed=0)[0].obj_id
