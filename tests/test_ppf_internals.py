"""PPF voting internals: the vectorised grid forms against per-pair definitions computed here."""
import numpy as np

from regtool.backends.ppf import alpha_grid, build_model, local_frames, point_pair_features


def _cloud(n=60, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * [0.05, 0.04, 0.03]
    normals = rng.normal(size=(n, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_features_of_a_hand_built_pair():
    # p_r at the origin with n_r = +z, p_i at (2, 0, 0) with n_i = +x: d = (2, 0, 0)
    F = point_pair_features(np.zeros((1, 3)), np.array([[0.0, 0, 1]]), np.array([[2.0, 0, 0]]),
                            np.array([[1.0, 0, 0]]))
    np.testing.assert_allclose(F, [[2.0, np.pi / 2, 0.0, np.pi / 2]], atol=1e-12)


def test_alpha_grid_is_the_angle_of_each_point_about_x_in_each_local_frame():
    points, normals = _cloud()
    frames = local_frames(points, normals)
    grid = alpha_grid(frames, points)
    for r, i in [(0, 1), (5, 17), (42, 3), (59, 58)]:
        local = frames[r, :3, :3] @ points[i] + frames[r, :3, 3]
        assert abs(grid[r, i] - np.arctan2(local[2], local[1])) < 1e-12
    # the frame moves its own point to the origin and its normal onto +x
    np.testing.assert_allclose(np.einsum("nij,nj->ni", frames[:, :3, :3], normals), np.tile([1.0, 0, 0], (60, 1)),
                               atol=1e-12)


def test_model_table_holds_every_ordered_pair_under_its_key():
    points, normals = _cloud()
    step, bins = 0.01, 30
    model = build_model(points, normals, step, bins, max_per_key=10_000)    # no thinning
    assert len(model.keys) == 60 * 59 and np.all(np.diff(model.keys) >= 0)
    for r, i in [(0, 1), (7, 30), (59, 0)]:
        F = point_pair_features(points[r], normals[r], points[i], normals[i])
        key = ((int(F[0] // step) * bins + int(F[1] // (np.pi / bins))) * bins
               + int(F[2] // (np.pi / bins))) * bins + int(F[3] // (np.pi / bins))
        lo, hi = model.key_starts[key], model.key_starts[key + 1]
        assert np.all(model.keys[lo:hi] == key) and r in model.ref_index[lo:hi]
    assert model.key_starts[-1] == len(model.keys)
    np.testing.assert_allclose(model.diameter, np.max(np.linalg.norm(points[:, None] - points[None], axis=2)))
