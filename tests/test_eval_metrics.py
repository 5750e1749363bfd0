"""Pose error metrics: each expected value is worked out by hand in the test."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regtool.errors import InputError
from regtool.eval import metrics as M

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.5)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def rz(deg):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return T


def box_corners(a=0.03, b=0.02, c=0.01):
    return np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)])


def test_identical_poses_give_zero_for_every_error():
    T = pose((0.3, -0.2, 0.5), (0.01, -0.02, 0.6))
    pts = box_corners()
    assert M.mssd(T, T, pts) == 0.0
    assert M.mspd(T, T, pts, K) == 0.0
    assert M.add(T, T, pts) == 0.0
    assert M.adds(T, T, pts) == 0.0
    assert M.rotation_error(T, T) == pytest.approx(0.0, abs=1e-6)
    assert M.translation_error(T, T) == 0.0


def test_known_camera_translation_gives_known_mssd_add_and_mspd():
    # Three model points; under T_gt (no rotation, 0.5 m ahead) their depths are 0.5, 0.5, 0.4 m.
    pts = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, -0.1]])
    T_gt = pose(t=(0.0, 0.0, 0.5))
    T_est = pose(t=(0.01, 0.0, 0.5))        # 1 cm sideways in the camera frame
    assert M.mssd(T_est, T_gt, pts) == pytest.approx(0.01)
    assert M.add(T_est, T_gt, pts) == pytest.approx(0.01)
    assert M.translation_error(T_est, T_gt) == pytest.approx(0.01)
    # The nearest point (z = 0.4 m) moves the most in the image: fx * dx / z = 500 * 0.01 / 0.4.
    assert M.mspd(T_est, T_gt, pts, K) == pytest.approx(12.5)
    # ADD-S: each moved point is 1 cm from its own GT point and farther from the others.
    assert M.adds(T_est, T_gt, pts) == pytest.approx(0.01)


def test_adds_is_below_add_when_points_slide_along_the_surface():
    line = np.stack([np.linspace(-0.05, 0.05, 11), np.zeros(11), np.zeros(11)], axis=1)
    T_gt = pose()
    T_est = pose(t=(0.01, 0.0, 0.5))        # slide by one point spacing along the line
    assert M.add(T_est, T_gt, line) == pytest.approx(0.01)
    assert M.adds(T_est, T_gt, line) == pytest.approx(0.01 / 11)   # only the end point is off


def test_pose_turned_by_a_symmetry_has_zero_mssd_mspd_but_positive_add():
    a, b = 0.03, 0.02
    pts = box_corners(a, b)
    symmetries = np.stack([np.eye(4), rz(180)])
    T_gt = pose((0.4, 0.1, -0.3), (0.02, 0.01, 0.7))
    T_est = T_gt @ rz(180)
    assert M.mssd(T_est, T_gt, pts, symmetries) == pytest.approx(0.0, abs=1e-12)
    assert M.mspd(T_est, T_gt, pts, K, symmetries) == pytest.approx(0.0, abs=1e-9)
    assert M.rotation_error(T_est, T_gt, symmetries) == pytest.approx(0.0, abs=1e-5)
    # Without symmetries every corner lands on its diagonal opposite in the xy plane.
    assert M.mssd(T_est, T_gt, pts) == pytest.approx(2 * np.hypot(a, b))
    assert M.add(T_est, T_gt, pts) == pytest.approx(2 * np.hypot(a, b))
    assert M.adds(T_est, T_gt, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.rotation_error(T_est, T_gt) == pytest.approx(180.0)


def test_symmetry_aware_errors_take_the_minimum_not_the_first_symmetry():
    pts = box_corners()
    symmetries = np.stack([np.eye(4), rz(180)])
    T_gt = pose()
    T_est = T_gt @ rz(180) @ rz(2)          # 2 degrees away from the symmetric pose
    assert M.rotation_error(T_est, T_gt, symmetries) == pytest.approx(2.0, abs=1e-6)
    assert M.mssd(T_est, T_gt, pts, symmetries) == pytest.approx(
        M.mssd(rz(2), np.eye(4), pts), rel=1e-9)


def test_discrete_symmetry_from_models_info_is_converted_from_mm_to_metres():
    flat = rz(180).copy()
    flat[:3, 3] = [10.0, 0.0, 0.0]          # a 180-degree turn about the axis x = 5 mm
    info = {"diameter": 100.0, "symmetries_discrete": [flat.ravel().tolist()]}
    sym = M.symmetries_from_models_info(info)
    assert sym.shape == (2, 4, 4)
    assert np.allclose(sym[0], np.eye(4))
    assert np.allclose(sym[1][:3, 3], [0.01, 0.0, 0.0])


def test_continuous_symmetry_about_an_offset_axis_is_discretised_finely():
    # A ring of radius 4 cm around the axis z through (10 mm, 20 mm) in the model frame.
    centre = np.array([0.01, 0.02, 0.0])
    angles = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = centre + 0.04 * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    info = {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [10, 20, 0]}]}
    sym = M.symmetries_from_models_info(info, max_sym_disc_step=0.01)
    n_steps = int(np.ceil(np.pi / 0.01))
    assert len(sym) == n_steps
    assert np.allclose(sym[0], np.eye(4))
    # Turning the ring 37 degrees about its own axis: the nearest discrete symmetry is at most half
    # a step (pi / n_steps rad) away, so points move at most radius * pi / n_steps.
    about_axis = np.eye(4)
    about_axis[:3, :3] = rz(37)[:3, :3]
    about_axis[:3, 3] = centre - rz(37)[:3, :3] @ centre
    T_gt = pose()
    T_est = T_gt @ about_axis
    assert M.mssd(T_est, T_gt, ring, sym) <= 0.04 * np.pi / n_steps + 1e-9
    assert M.mssd(T_est, T_gt, ring) > 0.02


def test_is_symmetric_distinguishes_identity_only():
    assert not M.is_symmetric(None)
    assert not M.is_symmetric(np.eye(4)[None])
    assert M.is_symmetric(np.stack([np.eye(4), rz(180)]))


def test_bad_pose_shape_raises_input_error_naming_the_argument():
    with pytest.raises(InputError, match="T_est"):
        M.mssd(np.eye(3), np.eye(4), box_corners())
    with pytest.raises(InputError, match="model_points"):
        M.add(np.eye(4), np.eye(4), np.zeros((0, 3)))


def test_models_info_with_both_kinds_combines_every_pair_of_them(tmp_path):
    import json

    flip = np.diag([1.0, -1.0, -1.0, 1.0])                # 180 degrees about x
    info = {"1": {"diameter": 50.0, "symmetries_discrete": [flip.ravel().tolist()],
                  "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
    path = tmp_path / "models_info.json"
    path.write_text(json.dumps(info))
    loaded = M.load_models_info(path)
    assert set(loaded) == {"1"}
    sym = M.symmetries_from_models_info(loaded["1"], max_sym_disc_step=0.1)
    n_steps = int(np.ceil(np.pi / 0.1))
    assert sym.shape == (2 * n_steps, 4, 4)
    assert np.allclose(sym[0], np.eye(4))
    assert any(np.allclose(S, flip) for S in sym)
    # every transform is a rigid motion
    for S in sym:
        assert np.allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-9)
