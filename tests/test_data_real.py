"""Real-depth pairs from the real YCB-V frame: the reference is the real view moved by a known
motion and z-buffered, the query the real view partly occluded; the ground truth must map one
onto the other and come from the frame's poses."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from regtool.data.real import occlude_half_plane, real_frame_pairs, zbuffer_view
from regtool.geometry.se3 import transform_points
from regtool.preprocess import backproject


@pytest.fixture(scope="module")
def real_pairs(real_frame):
    return real_frame_pairs(real_frame["dir"], n_pairs=3, seed=0)


def test_real_pairs_take_each_object_in_turn_with_the_frames_pose(real_pairs, real_frame):
    names = [o["name"] for o in real_frame["objects"]]
    assert [p.obj_id for p in real_pairs] == names
    for p, o in zip(real_pairs, real_frame["objects"]):
        np.testing.assert_allclose(p.T_query_m2c, np.asarray(o["T_model_to_camera"]), atol=1e-6)
        assert p.protocol == "real-frame" and 5.0 <= p.rotation_deg <= 60.0
        assert 0.08 < p.diameter < 0.2          # YCB objects of 10-20 cm


def test_ground_truth_maps_query_depth_onto_reference_depth(real_pairs):
    for p in real_pairs:
        q_pts, _ = backproject(p.query.depth_m, p.query.K, p.query.mask & (p.query.depth_m > 0))
        r_pts, _ = backproject(p.ref.depth_m, p.ref.K, p.ref.mask & (p.ref.depth_m > 0))
        d, _ = cKDTree(r_pts).query(transform_points(p.T_ref_from_query, q_pts))
        assert np.median(d) < 0.002, p.pair_id
        # and the inverse would not fit
        d_wrong, _ = cKDTree(r_pts).query(transform_points(np.linalg.inv(p.T_ref_from_query), q_pts))
        assert np.median(d_wrong) > 3 * np.median(d)


def test_zbuffer_keeps_the_nearest_point_and_its_colour():
    K = np.array([[100.0, 0, 10], [0, 100.0, 10], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.5]])
    cols = np.array([[255, 0, 0], [0, 255, 0]], np.uint8)
    depth, rgb, mask = zbuffer_view(pts, cols, K, (20, 20))
    assert mask.sum() == 4 and np.all(depth[mask] == 0.5) and np.all(rgb[mask] == [0, 255, 0])


def test_half_plane_occluder_removes_the_drawn_fraction():
    mask = np.zeros((100, 100), bool)
    mask[20:80, 20:80] = True
    out = occlude_half_plane(mask, np.random.default_rng(0), (0.3, 0.3))
    assert (out & ~mask).sum() == 0 and 1 - out.sum() / mask.sum() == pytest.approx(0.3, abs=0.03)
