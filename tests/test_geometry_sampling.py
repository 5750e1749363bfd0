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
    assert np.allclose(points[idx], points[idx])  # indices address the input points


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
