"""Classical backends (fpfh_ransac, fpfh_fgr, ppf, ppf_icp, icp): known random rigid motions of a
non-symmetric synthetic shape are recovered at asserted rates per rotation range (with noise and
outliers), symmetric shapes up to their symmetry, partial rendered views with the ground truth
built from two absolute poses, real sensor data, determinism and bad inputs."""
import os
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

import regtool
from regtool.errors import InputError
from regtool.geometry.se3 import invert_transform, make_transform, random_rotation, rotation_error_deg, transform_points
from regtool.preprocess import prepare_view
from tests._classical_shapes import (
    asymmetric_mesh,
    box_symmetries,
    cloud,
    moved_pair,
    object_pose,
    pose_errors,
    rendered_observations,
    rotation_about,
    symmetric_box_mesh,
)
from tests._examples import load_example

CLASSICAL = ("fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp", "icp")
EXTENT = 0.15   # the asymmetric shape's robust extent (m), about


def _success(T_est, T_gt, pts, rot_deg, disp_m):
    rot, disp = pose_errors(T_est, T_gt, pts)
    return rot < rot_deg and disp < disp_m


def _success_rate(method, lo_deg, hi_deg, trials, seed, rot_deg, disp_m, shift=0.05, **options):
    rng = np.random.default_rng(seed)
    mesh = asymmetric_mesh()
    ok = 0
    for _ in range(trials):
        T = make_transform(random_rotation(rng, hi_deg, lo_deg), rng.normal(size=3) * shift / np.sqrt(3))
        q, r = moved_pair(mesh, T, rng, n=1000, noise=0.0005, outlier_frac=0.05)
        res = regtool.register(q, r, method=method, seed=0, **options)
        ok += _success(res.transformation, T, np.asarray(q.points)[:1000], rot_deg, disp_m)
    return ok / trials


def test_all_classical_backends_are_registered():
    assert set(CLASSICAL) <= set(regtool.methods())


# (method, rotation range deg, minimum success rate, success = rotation error deg, centroid error m)
RATES = [
    ("fpfh_ransac", (0, 90), 0.8, 15.0, 0.1 * EXTENT),
    ("fpfh_ransac", (90, 180), 0.7, 15.0, 0.1 * EXTENT),
    ("fpfh_fgr", (0, 90), 0.8, 15.0, 0.1 * EXTENT),
    ("fpfh_fgr", (90, 180), 0.7, 15.0, 0.1 * EXTENT),
    # ppf runs 6 trials: 0.8 asks 5 of 6 (0.9 would ask all 6, a check of every motion, not a rate)
    ("ppf", (0, 90), 0.8, 15.0, 0.1 * EXTENT),
    ("ppf", (90, 180), 0.8, 15.0, 0.1 * EXTENT),
    ("ppf_icp", (0, 180), 0.8, 2.0, 0.02 * EXTENT),
    ("icp", (0, 30), 0.9, 2.0, 0.02 * EXTENT),
]


@pytest.mark.parametrize("method,angles,min_rate,rot_deg,disp_m", RATES,
                         ids=[f"{m}-{a[0]}-{a[1]}deg" for m, a, *_ in RATES])
def test_backend_recovers_random_motions_of_an_asymmetric_shape_with_noise_and_outliers(
        method, angles, min_rate, rot_deg, disp_m):
    trials = 6 if method.startswith("ppf") else 10
    rate = _success_rate(method, angles[0], angles[1], trials, seed=zlib.crc32(method.encode()) % 1000 + angles[0],
                         rot_deg=rot_deg, disp_m=disp_m, shift=0.01 if method == "icp" else 0.05)
    assert rate >= min_rate, f"{method} {angles}: success rate {rate:.2f} < {min_rate}"


def test_icp_alone_does_not_recover_a_half_turn():
    """The success-rate test can fail: local ICP has no business solving 150+ degrees."""
    assert _success_rate("icp", 150, 180, 4, seed=1, rot_deg=2.0, disp_m=0.003) < 0.5


def _half_turn_started_near_the_truth(trials: int, seed: int, start_deg: float, **options) -> float:
    """Success rate of ``icp`` with ``init`` = the true half turn moved by ``start_deg`` about a
    random axis through the shape and 3 mm: what a tracker's previous pose gives it."""
    rng = np.random.default_rng(seed)
    mesh = asymmetric_mesh()
    ok = 0
    for _ in range(trials):
        T = make_transform(random_rotation(rng, 180, 150), rng.normal(size=3) * 0.01)
        q, r = moved_pair(mesh, T, rng, n=1000, noise=0.0005, outlier_frac=0.05)
        centre = np.asarray(r.points).mean(axis=0)
        start = rotation_about(centre, random_rotation(rng, start_deg, start_deg),
                               0.003 * rng.normal(size=3) / np.sqrt(3)) @ T
        res = regtool.register(q, r, method="icp", init=start, **options)
        assert res.info["initial_pose"] == "init"
        ok += _success(res.transformation, T, np.asarray(q.points)[:1000], 2.0, 0.02 * EXTENT)
    return ok / trials


@pytest.mark.parametrize("options", [{}, load_example("tracking_study").TRACK_OPTIONS],
                         ids=["default-levels", "tracking-recipe"])
def test_icp_from_init_near_a_half_turn_recovers_it(options):
    """The half turn that centroid-started ICP misses (above), from 8 deg off the truth."""
    assert _half_turn_started_near_the_truth(5, seed=2, start_deg=8.0, **options) >= 0.8


@pytest.mark.parametrize("init,field", [(np.eye(3), "shape"), (np.full((4, 4), np.nan), "NaN"),
                                        (np.diag([1.0, 1.0, 2.0, 1.0]), "rotation"), ("identity", "numeric")])
def test_icp_init_that_is_not_a_rigid_transform_is_an_input_error(init, field):
    q, r = _pair_for_determinism()
    with pytest.raises(InputError, match=f"init.*{field}|{field}.*init|init: expected"):
        regtool.register(q, r, method="icp", init=init)


def test_icp_init_keeps_every_digit_so_two_nearby_starts_are_two_backends():
    """Backend instances are kept per repr of their options: a start 1e-12 m away must not reuse
    the other's instance (a tracker's consecutive poses can be that close)."""
    from regtool.backends.registry import get_backend

    T = np.eye(4)
    T[0, 3] = 0.1
    T_near = T.copy()
    T_near[0, 3] = 0.1 + 1e-12          # numpy's repr prints both as 0.1
    a, b = get_backend("icp", {"init": T}), get_backend("icp", {"init": T_near})
    assert a is not b and b.options.init[0][3] == 0.1 + 1e-12 and a.options.init == tuple(map(tuple, T))


@pytest.mark.parametrize("method", ["fpfh_ransac", "ppf"])
def test_symmetric_box_is_recovered_up_to_its_symmetries(method):
    rng = np.random.default_rng(11)
    mesh = symmetric_box_mesh()
    syms = box_symmetries()
    ok = 0
    for _ in range(5):
        T = make_transform(random_rotation(rng), rng.normal(size=3) * 0.02)
        q, r = moved_pair(mesh, T, rng, n=1000)
        res = regtool.register(q, r, method=method)
        # the reference is in the model frame: S @ T is as right as T for every symmetry S
        errors = [rotation_error_deg(res.transformation, S @ T) for S in syms]
        ok += min(errors) < 15.0
    assert ok >= 4


def test_pose_convention_gt_from_two_absolute_poses_on_rendered_partial_views():
    """Render the shape at T_query (model->query camera) and T_ref; the result must match
    T_ref @ inv(T_query) (so p_ref = R p_query + t), and not its inverse."""
    rng = np.random.default_rng(12)
    mesh = asymmetric_mesh()
    ok = 0
    for _ in range(3):
        T_q = object_pose(random_rotation(rng), 0.5)
        T_r = object_pose(random_rotation(rng, 30.0, 20.0) @ T_q[:3, :3], 0.55) @ make_transform(np.eye(3), [0.01, 0, 0])
        views = rendered_observations(mesh, (T_q, T_r), rng)
        res = regtool.register(views[0], views[1], method="fpfh_ransac", refine="point_to_plane")
        T_gt = T_r @ invert_transform(T_q)
        pts_q = prepare_view(views[0]).points
        # a model point seen by both: p_ref = R p_query + t
        p_model = np.array([[0.01, 0.0, 0.02]])
        p_q, p_r = transform_points(T_q, p_model), transform_points(T_r, p_model)
        assert np.allclose(transform_points(T_gt, p_q), p_r)
        if _success(res.transformation, T_gt, pts_q, 5.0, 0.005):
            ok += 1
            assert not _success(res.transformation, invert_transform(T_gt), pts_q, 5.0, 0.005)
    assert ok >= 2


@pytest.mark.parametrize("method", ["ppf_icp", "icp", "fpfh_fgr"])
def test_other_backends_recover_rendered_partial_views_at_small_motions(method):
    """At least 2 of 3 rendered pairs: one pair's outcome is not a rate (fpfh_fgr missed 1 of 12
    such pairs, by 115 deg, when measured; FGR's matches move with the FPFH features' last bits)."""
    rng = np.random.default_rng(13)
    mesh = asymmetric_mesh()
    ok = 0
    for _ in range(3):
        T_q = object_pose(random_rotation(rng), 0.5)
        T_r = object_pose(random_rotation(rng, 15.0, 10.0) @ T_q[:3, :3], 0.52)
        views = rendered_observations(mesh, (T_q, T_r), rng)
        res = regtool.register(views[0], views[1], method=method, refine="point_to_plane")
        T_gt = T_r @ invert_transform(T_q)
        ok += _success(res.transformation, T_gt, prepare_view(views[0]).points, 5.0, 0.005)
    assert ok >= 2, (method, ok)


def _real_query_and_moved_ref(real_frame, obj, rng, max_deg=30.0):
    f = real_frame
    obs = regtool.Observation(rgb=f["rgb"], depth=f["depth"], K=f["K"], mask=f["label"] == obj["label_id"],
                              depth_scale=f["depth_scale"])
    view = prepare_view(obs)
    # the object turns about its own centre, so the surface still faces the (reference) camera
    T = rotation_about(view.centre, random_rotation(rng, max_deg, 10.0), rng.normal(size=3) * 0.01)
    ref_pts = transform_points(T, view.points) + rng.normal(scale=0.001, size=view.points.shape)
    return cloud(view.points, colors=view.colors), cloud(ref_pts, colors=view.colors), T, view.points


@pytest.mark.parametrize("method", CLASSICAL)
def test_every_backend_runs_on_real_sensor_noise(real_frame, method):
    """Every run is a valid result; accuracy is a rate, at least 2 of 3 known motions (fpfh_fgr
    missed 2 of 24 such motions, by 20 and 77 deg, when measured)."""
    rng = np.random.default_rng(14)
    obj = real_frame["objects"][CLASSICAL.index(method) % 3]
    ok, errors = 0, []
    for _ in range(3 if method != "icp" else 1):
        q, r, T, pts = _real_query_and_moved_ref(real_frame, obj, rng)
        res = regtool.register(q, r, method=method)
        assert np.all(np.isfinite(res.transformation)) and 0.0 <= res.confidence <= 1.0
        assert not res.failed, res.info
        assert len(res.correspondences) > 0 and res.correspondences.max(axis=0)[0] < len(res.query_points)
        ok += _success(res.transformation, T, pts, 10.0, 0.01)
        errors.append(pose_errors(res.transformation, T, pts))
    if method != "icp":    # icp from the centroid is not expected to fix 10-30 deg on every object
        assert ok >= 2, (method, obj["name"], errors)


def test_real_frame_observations_of_the_same_view_register_to_the_identity(real_frame):
    f = real_frame
    obj = f["objects"][0]
    obs = regtool.Observation(rgb=f["rgb"], depth=f["depth"], K=f["K"], mask=f["label"] == obj["label_id"],
                              depth_scale=f["depth_scale"])
    for method in ("fpfh_ransac", "ppf"):
        res = regtool.register(obs, obs, method=method, refine="point_to_plane")
        assert _success(res.transformation, np.eye(4), prepare_view(obs).points, 1.0, 0.002), method
        assert res.confidence > 0.5


def test_confidence_is_low_for_unrelated_clouds():
    rng = np.random.default_rng(15)
    mesh = asymmetric_mesh()
    q, r = moved_pair(mesh, np.eye(4), rng, n=1000)
    noise = cloud(rng.uniform(-0.07, 0.07, size=(1000, 3)) + [0.0, 0.0, 0.5])
    good = regtool.register(q, r, method="fpfh_ransac")
    bad = regtool.register(noise, r, method="fpfh_ransac")
    assert good.confidence > 0.5 and bad.confidence < good.confidence


# ---------------------------------------------------------------------------- determinism
def _pair_for_determinism():
    rng = np.random.default_rng(16)
    T = make_transform(random_rotation(rng, 120.0, 60.0), [0.02, -0.01, 0.03])
    return moved_pair(asymmetric_mesh(), T, rng, n=1000, outlier_frac=0.1)


@pytest.mark.parametrize("method", ["fpfh_ransac", "fpfh_fgr", "ppf"])
def test_same_inputs_and_seed_give_bitwise_the_same_pose(method):
    q, r = _pair_for_determinism()
    a = regtool.register(q, r, method=method, seed=3)
    b = regtool.register(q, r, method=method, seed=3)
    assert np.array_equal(a.transformation, b.transformation)
    assert np.array_equal(a.correspondences, b.correspondences) and a.confidence == b.confidence


@pytest.mark.parametrize("method", ["ppf_icp", "icp"])
def test_icp_based_backends_repeat_to_floating_point_precision(method):
    """Open3D's ICP sums its normal equations over threads, in varying order: last-bit differences."""
    q, r = _pair_for_determinism()
    a = regtool.register(q, r, method=method, seed=3)
    b = regtool.register(q, r, method=method, seed=3)
    assert np.allclose(a.transformation, b.transformation, atol=1e-9, rtol=0)


def test_fpfh_ransac_is_reproducible_in_a_fresh_single_threaded_process():
    """A new interpreter with one OpenMP thread (Open3D's RANSAC would differ with the thread
    count) gives bitwise the same poses."""
    code = (
        "import numpy as np, regtool\n"
        "from tests.test_backends_classical import _pair_for_determinism\n"
        "q, r = _pair_for_determinism()\n"
        "for m in ('fpfh_ransac', 'fpfh_fgr'):\n"
        "    print(regtool.register(q, r, method=m, seed=3).transformation.tobytes().hex())\n")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    q, r = _pair_for_determinism()
    here = [regtool.register(q, r, method=m, seed=3).transformation.tobytes().hex() for m in ("fpfh_ransac", "fpfh_fgr")]
    assert out.stdout.split() == here


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("method", ["fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp"])
def test_too_few_points_for_the_backend_give_a_confidence_zero_failure(method):
    rng = np.random.default_rng(17)
    # 60 points in 3 tight clumps: the voxel grid leaves 3 points
    pts = np.vstack([rng.normal(scale=2e-4, size=(20, 3)) + c for c in ([0, 0, 0.5], [0.05, 0, 0.5], [0, 0.05, 0.5])])
    res = regtool.register(cloud(pts), cloud(pts), method=method)
    assert np.all(np.isfinite(res.transformation))
    assert res.confidence == 0.0 and res.failed, (method, res.info)


def test_icp_needs_only_a_handful_of_points_and_aligns_three_clumps():
    rng = np.random.default_rng(17)
    pts = np.vstack([rng.normal(scale=2e-4, size=(20, 3)) + c for c in ([0, 0, 0.5], [0.05, 0, 0.5], [0, 0.05, 0.5])])
    res = regtool.register(cloud(pts), cloud(pts), method="icp")
    assert np.allclose(res.transformation, np.eye(4), atol=1e-6)


@pytest.mark.parametrize("method", CLASSICAL)
def test_degenerate_collinear_and_planar_clouds_never_crash(method):
    t = np.linspace(0.0, 0.1, 200)
    line = np.stack([t, 0.3 * t, 0.5 + 0.1 * t], axis=1)
    u, v = np.meshgrid(np.linspace(0, 0.1, 30), np.linspace(0, 0.1, 30))
    plane = np.stack([u.ravel(), v.ravel(), np.full(u.size, 0.5)], axis=1)
    for pts in (line, plane):
        res = regtool.register(cloud(pts), cloud(pts), method=method)
        assert np.all(np.isfinite(res.transformation)) and 0.0 <= res.confidence <= 1.0


@pytest.mark.parametrize("method,option", [("fpfh_ransac", {"voxel_rel": -0.1}), ("fpfh_fgr", {"feature_max_nn": 0}),
                                           ("ppf", {"angle_bins": 0}), ("ppf_icp", {"refine_method": "nope"}),
                                           ("icp", {"refine_method": "nope"}), ("ppf", {"voxel_size": 0.01})])
def test_invalid_or_unknown_backend_options_are_input_errors(method, option):
    q, r = _pair_for_determinism()
    with pytest.raises(InputError):
        regtool.register(q, r, method=method, **option)
