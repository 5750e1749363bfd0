"""Sampling (FPS, voxel, random) and camera-oriented normals: regtool.geometry.sampling/normals."""
import numpy as np
import pytest

from regtool._o3d import o3d
from regtool.errors import InputError
from regtool.geometry.normals import (
    downsample_with_normals,
    estimate_normals_towards_camera,
    normal_radius,
    normals_towards_camera,
)
from regtool.geometry.sampling import farthest_point_indices, random_indices, voxel_downsample


def test_random_indices_are_distinct_sorted_and_reproducible_from_the_seed():
    a = random_indices(1000, 100, seed=3)
    assert len(a) == 100 and len(np.unique(a)) == 100 and np.all(np.diff(a) > 0)
    assert np.array_equal(a, random_indices(1000, 100, seed=3))
    assert not np.array_equal(a, random_indices(1000, 100, seed=4))
    assert np.array_equal(random_indices(50, 100, seed=0), np.arange(50))


def test_farthest_point_sampling_takes_one_point_from_each_far_apart_cluster():
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.0]])
    labels = np.repeat(np.arange(5), 40)
    points = centres[labels] + rng.normal(scale=0.01, size=(200, 3))
    idx = farthest_point_indices(points, 5, seed=1)
    assert sorted(labels[idx].tolist()) == [0, 1, 2, 3, 4]
    assert np.array_equal(idx, farthest_point_indices(points, 5, seed=1))


def _greedy_farthest_points(points: np.ndarray, first: int, n: int) -> list:
    """Farthest point sampling written out: from ``first``, add the point farthest from those taken."""
    taken, dist = [first], np.linalg.norm(points - points[first], axis=1)
    for _ in range(n - 1):
        taken.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[taken[-1]], axis=1))
    return taken


def test_farthest_point_indices_are_the_greedy_farthest_points_of_the_input():
    """The returned indices address the INPUT points: they are the set that greedy farthest point
    sampling (written out here) takes from one of them, not merely valid indices."""
    rng = np.random.default_rng(2)
    points = rng.uniform(-0.1, 0.1, size=(300, 3))
    for seed in range(3):
        idx = farthest_point_indices(points, 25, seed=seed)
        assert idx.dtype == np.int64 and len(np.unique(idx)) == 25
        greedy_sets = [sorted(_greedy_farthest_points(points, int(first), 25)) for first in idx]
        assert sorted(idx.tolist()) in greedy_sets, seed
    # a hand-worked line: from 0, the far end 10, then 5 (halfway), then 2 or 8 (both 2 from the taken)
    line = np.array([[x, 0.0, 0.0] for x in (0.0, 1.0, 2.0, 5.0, 8.0, 9.0, 10.0)])
    start = next(s for s in range(100) if farthest_point_indices(line, 1, seed=s).tolist() == [0])
    assert sorted(farthest_point_indices(line, 3, seed=start).tolist()) == [0, 3, 6]
    assert sorted(farthest_point_indices(line, 4, seed=start).tolist()) in ([0, 2, 3, 6], [0, 3, 4, 6])
    # distances alone decide: the input moved rigidly gives the same indices
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    idx = farthest_point_indices(points, 25, seed=0)
    assert np.array_equal(farthest_point_indices(points @ R.T + [0.5, -0.2, 0.9], 25, seed=0), idx)


def test_voxel_downsample_averages_the_points_of_each_cell():
    # pairs of points 1 mm apart, pairs 3 cm apart (Open3D centres its grid on the lowest point,
    # so no pair straddles a 1 cm cell): one
    # averaged point per pair
    first = np.array([[0.03 * k, 0.01, 0.02] for k in range(5)])
    points = np.vstack([first, first + [0.001, 0.0, 0.0]])
    down = np.asarray(voxel_downsample(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)), 0.01).points)
    assert len(down) == 5
    assert np.allclose(np.sort(down, axis=0), first + [0.0005, 0.0, 0.0])


def test_voxel_downsample_rejects_empty_clouds_and_bad_voxel_sizes():
    with pytest.raises(InputError, match="empty"):
        voxel_downsample(o3d.geometry.PointCloud(), 0.01)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(20, 3)))
    for voxel in (0.0, -1.0, float("nan")):
        with pytest.raises(InputError, match="voxel"):
            voxel_downsample(pcd, voxel)


def test_normals_of_a_plane_in_front_of_the_camera_face_the_camera():
    u, v = np.meshgrid(np.linspace(-0.05, 0.05, 20), np.linspace(-0.05, 0.05, 20))
    points = np.stack([u.ravel(), v.ravel(), np.full(u.size, 0.5)], axis=1)
    normals = normals_towards_camera(points, radius=0.02)
    assert np.allclose(normals, [0, 0, -1], atol=1e-6)


def test_normals_of_a_sphere_cap_point_back_towards_the_camera():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < 0]                      # the half facing the camera at the origin
    centre = np.array([0.0, 0.0, 0.6])
    points = centre + 0.05 * d
    normals = normals_towards_camera(points, radius=0.015)
    assert np.all(np.sum(normals * -points, axis=1) > 0)            # towards the camera
    assert np.median(np.sum(normals * d, axis=1)) > 0.99             # and along the outward radius


def test_normal_radius_is_a_fraction_of_the_reference_extent():
    assert normal_radius(0.2, 0.05) == pytest.approx(0.01)
    with pytest.raises(InputError, match="ref_extent"):
        normal_radius(0.0)


def test_normals_need_three_points():
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.zeros((2, 3))))
    with pytest.raises(InputError, match="at least 3"):
        estimate_normals_towards_camera(pcd, 0.01)


def test_downsample_with_normals_keeps_given_normals_and_estimates_missing_ones():
    u, v = np.meshgrid(np.linspace(-0.05, 0.05, 30), np.linspace(-0.05, 0.05, 30))
    points = np.stack([u.ravel(), v.ravel(), np.full(u.size, 0.5)], axis=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    estimated = downsample_with_normals(pcd, 0.01, 0.025)
    assert np.allclose(np.asarray(estimated.normals), [0, 0, -1], atol=1e-6)
    assert not pcd.has_normals()                               # input untouched
    pcd.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (len(points), 1)))
    kept = downsample_with_normals(pcd, 0.01, 0.025)
    assert np.allclose(np.asarray(kept.normals), [0, 0, 1], atol=1e-6)
