"""VSD (BOP'19): planes at known offsets, visibility against the test depth, and the renderer."""
import numpy as np
import pytest

from regtool.eval import metrics as M

K = np.array([[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]])
H, W = 48, 64
DIAMETER = 0.1


def plane(depth_m, rows=slice(14, 34), cols=slice(22, 42)):
    """A 20 x 20 px fronto-parallel patch at depth_m around the principal point, 0 elsewhere."""
    img = np.zeros((H, W))
    img[rows, cols] = depth_m
    return img


def test_depth_to_distance_scales_by_the_ray_length():
    depth = np.full((H, W), 2.0)
    dist = M.depth_to_distance(depth, K)
    assert dist[24, 32] == pytest.approx(2.0)                 # on the optical axis
    u = 32 + 30
    assert dist[24, u] == pytest.approx(2.0 * np.sqrt(1 + (30 / 500) ** 2))
    assert M.depth_to_distance(np.zeros((H, W)), K).max() == 0.0


def test_vsd_of_identical_renderings_is_zero():
    gt = plane(1.0)
    assert np.all(M.vsd_from_depths(gt, gt, gt, K, DIAMETER) == 0.0)


def test_vsd_of_a_plane_pushed_back_22mm_fails_small_taus_only():
    # 22 mm behind: every visible pixel differs by ~0.22 diameters (x ray factor <= 1.0008), so
    # the step cost is 1 for tau <= 0.2 and 0 for tau >= 0.25. The estimate is 22 mm behind the
    # observed surface (> delta 15 mm) but still counts as visible where the GT is visible.
    gt = plane(1.0)
    est = plane(1.022)
    err = M.vsd_from_depths(est, gt, gt, K, DIAMETER)
    assert err.shape == (10,)
    assert np.allclose(err, [1, 1, 1, 1, 0, 0, 0, 0, 0, 0])


def test_vsd_of_a_sideways_shift_counts_the_symmetric_difference():
    # Same depth, estimate shifted 5 columns: 400 GT px, 400 estimate px, 300 in common.
    gt = plane(1.0)
    est = plane(1.0, cols=slice(27, 47))
    # Test depth missing outside the object -> the estimate's extra 100 px count as visible:
    # error = (500 - 300) / 500 for every tau.
    assert np.allclose(M.vsd_from_depths(est, gt, gt, K, DIAMETER), 0.4)
    # A far background wall (2 m) does not hide the estimate either.
    wall = np.where(gt > 0, gt, 2.0)
    assert np.allclose(M.vsd_from_depths(est, gt, wall, K, DIAMETER), 0.4)
    # An occluder 0.5 m in front of the extra columns hides them: error = (400 - 300) / 400.
    occluded = gt.copy()
    occluded[14:34, 42:47] = 0.5
    assert np.allclose(M.vsd_from_depths(est, gt, occluded, K, DIAMETER), 0.25)


def test_vsd_treats_nan_test_depth_as_missing_hence_visible():
    gt = plane(1.0)
    est = plane(1.0, cols=slice(27, 47))
    nan_test = np.where(gt > 0, gt, np.nan)
    assert np.allclose(M.vsd_from_depths(est, gt, nan_test, K, DIAMETER), 0.4)


def test_vsd_is_one_when_nothing_renders():
    gt = plane(1.0)
    empty = np.zeros((H, W))
    assert np.all(M.vsd_from_depths(empty, empty, gt, K, DIAMETER) == 1.0)
    assert np.all(M.vsd_from_depths(empty, gt, gt, K, DIAMETER) == 1.0)


def test_vsd_with_the_regtool_renderer_matches_the_plane_reasoning():
    render = pytest.importorskip("regtool.data.render")
    from regtool._o3d import o3d

    # A 40 cm x 40 cm x 2 mm slab facing the camera 0.5 m away fills the image under both poses;
    # diameter taken as 0.1 m.
    slab = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.002)
    slab.translate((-0.2, -0.2, 0.0))           # front face on z = 0 of the model frame
    T_gt = np.eye(4)
    T_gt[2, 3] = 0.5
    depth_gt = render.render_depth(slab, T_gt, K, W, H)
    assert depth_gt[24, 32] == pytest.approx(0.5, abs=1e-5)
    assert depth_gt.min() > 0
    assert np.all(M.vsd(T_gt, T_gt, slab, depth_gt, K, DIAMETER) == 0.0)
    T_back = T_gt.copy()
    T_back[2, 3] += 0.022
    err = M.vsd(T_back, T_gt, slab, depth_gt, K, DIAMETER)
    assert np.allclose(err, [1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
