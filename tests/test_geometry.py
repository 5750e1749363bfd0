import numpy as np
import pytest
import torch

from regtool.errors import InputError
from regtool.geometry import (check_transform, invert_transform, make_transform, random_rotation,
                              rotation_error_deg, transform_points, translation_error,
                              weighted_kabsch, weighted_svd_torch)


def _random_T(rng):
    return make_transform(random_rotation(rng), rng.normal(size=3))


def test_transform_points_follows_the_row_vector_convention():
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])   # +90 deg about z
    T = make_transform(R, [1, 2, 3])
    assert np.allclose(transform_points(T, [[1, 0, 0]]), [[1, 3, 3]])


def test_invert_transform_composes_to_identity():
    rng = np.random.default_rng(0)
    T = _random_T(rng)
    assert np.allclose(invert_transform(T) @ T, np.eye(4))


def test_rotation_error_of_a_known_angle():
    rng = np.random.default_rng(1)
    R = random_rotation(rng, max_angle_deg=37, min_angle_deg=37)
    assert rotation_error_deg(R, np.eye(3)) == pytest.approx(37, abs=1e-6)
    assert translation_error(make_transform(np.eye(3), [3, 4, 0]), np.eye(4)) == pytest.approx(5)


def test_weighted_kabsch_recovers_a_pose_exactly_and_ignores_zero_weights():
    rng = np.random.default_rng(2)
    T = _random_T(rng)
    src = rng.normal(size=(50, 3))
    tgt = transform_points(T, src)
    tgt[:10] += rng.normal(size=(10, 3)) * 5     # outliers with zero weight
    w = np.ones(50)
    w[:10] = 0
    assert np.allclose(weighted_kabsch(src, tgt, w), T, atol=1e-9)


def test_weighted_kabsch_fixes_reflections():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    tgt = src * [1, 1, -1]    # a mirror image: the best proper rotation has det +1
    R = weighted_kabsch(src, tgt)[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_batched_torch_svd_matches_numpy():
    rng = np.random.default_rng(4)
    Ts = [_random_T(rng) for _ in range(3)]
    src = rng.normal(size=(3, 30, 3))
    tgt = np.stack([transform_points(T, s) for T, s in zip(Ts, src)])
    w = rng.uniform(0.1, 1, size=(3, 30))
    out = weighted_svd_torch(torch.tensor(src), torch.tensor(tgt), torch.tensor(w)).numpy()
    for k in range(3):
        assert np.allclose(out[k], Ts[k], atol=1e-8)
        assert np.allclose(out[k], weighted_kabsch(src[k], tgt[k], w[k]), atol=1e-8)


def test_check_transform_rejects_nan_and_non_rotations():
    with pytest.raises(InputError, match="NaN"):
        check_transform(np.full((4, 4), np.nan), "pose")
    with pytest.raises(InputError, match="rotation"):
        check_transform(np.diag([2.0, 1, 1, 1]), "pose")
    with pytest.raises(InputError, match="shape"):
        check_transform(np.eye(3), "pose")


def test_mask_bounds_by_hand_grown_and_clipped():
    from regtool.geometry.camera import mask_bounds

    mask = np.zeros((6, 8), bool)
    mask[2, 3] = mask[4, 6] = True               # rows 2..4, columns 3..6
    assert mask_bounds(mask) == (2, 5, 3, 7)
    assert mask_bounds(mask, grow=1) == (1, 6, 2, 8)
    assert mask_bounds(mask, grow=3) == (0, 6, 0, 8)   # clipped to the image
    assert mask_bounds(np.zeros((6, 8), bool)) is None
    rng = np.random.default_rng(0)
    for _ in range(20):                           # against the mask's nonzero pixels
        m = rng.random((30, 40)) < rng.uniform(0.001, 0.05)
        if not m.any():
            continue
        ys, xs = np.nonzero(m)
        assert mask_bounds(m) == (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1)
