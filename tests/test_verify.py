"""regtool.verify: the render-and-compare pose verifier, on hand-built scenes."""
import json
import subprocess
import sys

import numpy as np
import pytest

import regtool
from regtool.geometry.se3 import make_transform
from regtool.preprocess import PreparedView, prepare_pair
from regtool.verify import IsotonicCalibration, PoseVerifier, Verifier, score_poses, verify_pose
from regtool.verify.render_compare import NORMAL_STRIDE_CELLS, ViewImages, depth_normals, direction_terms, invert_many
from regtool.verify.scoring import HandScorer, LinearScorer, scorer_from_dict
from tests._classical_shapes import K_TEST, asymmetric_mesh, object_pose, render_view, rotation_about

HAND = Verifier(HandScorer())


def rotation_matrix(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about ``axis`` (Rodrigues)."""
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix()


def _observation(depth, rgb, mask):
    return regtool.Observation(rgb=rgb, depth=depth.astype(np.float32), K=K_TEST, mask=mask, depth_scale=1.0)


def _render_with_occluder(mesh, T_m2c, occluder_cam):
    """Depth/RGB of mesh + an occluder given in CAMERA coordinates, and the object's VISIBLE mask."""
    occ = regtool._o3d.o3d.geometry.TriangleMesh(occluder_cam)
    occ.transform(np.linalg.inv(T_m2c))
    depth, rgb, _ = render_view(mesh + occ, T_m2c)
    depth_obj, _, mask_obj = render_view(mesh, T_m2c)
    visible = mask_obj & (np.abs(depth - depth_obj) < 1e-6)
    return depth, rgb, visible


@pytest.fixture(scope="module")
def scene():
    """An asymmetric object seen from two viewpoints 35 deg apart, each in front of a plane."""
    mesh = asymmetric_mesh()
    T_q = object_pose(rotation_matrix([1.0, 0.3, 0.0], 25.0), 0.5)
    T_r = object_pose(rotation_matrix([0.2, 1.0, 0.1], -10.0), 0.55)
    q = _observation(*render_view(mesh, T_q))
    r = _observation(*render_view(mesh, T_r))
    return {"mesh": mesh, "T_q": T_q, "T_r": T_r, "q": q, "r": r, "T_gt": T_r @ np.linalg.inv(T_q)}


def test_correct_pose_scores_higher_than_one_flipped_180_deg_about_the_viewing_axis(scene):
    qv, rv = prepare_pair(scene["q"], scene["r"])
    flip = scene["T_gt"] @ rotation_about(qv.centre, rotation_matrix([0, 0, 1], 180.0))
    for verifier in (HAND, Verifier.load()):
        scores, terms = score_poses(qv, rv, np.stack([scene["T_gt"], flip]), verifier)
        assert scores[0] > scores[1]
    assert terms["r2q_consistent"][0] > 0.8 and terms["q2r_consistent"][0] > 0.8
    assert terms["r2q_consistent"][1] < terms["r2q_consistent"][0] - 0.3


def test_a_pose_that_puts_points_in_front_of_the_observed_depth_is_penalised(scene):
    """Query points moved 0.2 x extent towards the reference camera lie in front of the observed
    surface there (free space): violations, and a lower score than the right pose."""
    qv, rv = prepare_pair(scene["q"], scene["r"])
    closer = make_transform(np.eye(3), [0.0, 0.0, -0.2 * rv.extent]) @ scene["T_gt"]
    scores, terms = score_poses(qv, rv, np.stack([scene["T_gt"], closer]), HAND)
    assert terms["q2r_violation"][1] > 0.8 and terms["q2r_violation"][0] < 0.05
    assert scores[1] < scores[0] - 1.0


def test_an_occluded_but_correct_pose_is_not_penalised(scene):
    """A plate in front of the query's object hides about half of it; the query mask is the
    visible part. The right pose puts the hidden reference points BEHIND the plate (occluded,
    allowed), not in front of anything, and still beats the flipped pose."""
    o3d = regtool._o3d.o3d
    plate = o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.005)
    plate.translate((-0.2, -0.1, 0.40))                    # covers x < 0 at 0.40 m, in the query camera
    depth, rgb, visible = _render_with_occluder(scene["mesh"], scene["T_q"], plate)
    q_occ = _observation(depth, rgb, visible)
    qv, rv = prepare_pair(q_occ, scene["r"])
    qv_full, _ = prepare_pair(scene["q"], scene["r"])
    flip = scene["T_gt"] @ rotation_about(qv_full.centre, rotation_matrix([0, 0, 1], 180.0))
    scores, terms = score_poses(qv, rv, np.stack([scene["T_gt"], flip]), HAND)
    assert terms["r2q_occluded"][0] > 0.3                 # the hidden half is occluded ...
    assert terms["r2q_violation"][0] < 0.05               # ... and not a free-space violation
    assert scores[0] > scores[1]
    full_scores, full = score_poses(qv_full, rv, scene["T_gt"][None], HAND)
    for name in ("r2q_silhouette", "r2q_sil_precision"):    # hidden points do not draw: no penalty
        assert terms[name][0] > full[name][0] - 0.05
    assert scores[0] > 0.5 * full_scores[0]


def _flat_view(z: float, shape=(40, 50)):
    """A PreparedView of a fronto-parallel plane at depth z (m), all pixels in the mask."""
    H, W = shape
    K = np.array([[50.0, 0, 25.0], [0, 50.0, 20.0], [0, 0, 1]])
    v, u = np.mgrid[:H, :W]
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], np.full(u.shape, z)], -1).reshape(-1, 3)
    rgb = np.full((H, W, 3), 128, np.uint8)
    rgb[:, : W // 2] = 30
    pix = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    return PreparedView(points=pts, pixels=pix, colors=rgb[v.ravel(), u.ravel()] / 255.0,
                        mask=np.ones((H, W), bool), rgb=rgb, K=K, depth_m=np.full((H, W), z), extent=1.0,
                        centre=np.array([0, 0, z]))


def test_view_images_gathers_equal_per_pixel_indexing():
    """The verifier's lookups (colour through the per-channel table, images through flat indices)
    give exactly what normalising and indexing each pixel gives."""
    rng = np.random.default_rng(3)
    view = _flat_view(1.0)
    view.rgb[:] = rng.integers(0, 256, view.rgb.shape, dtype=np.uint8)
    images = ViewImages(view)
    vi, ui = rng.integers(0, images.H, (4, 30)), rng.integers(0, images.W, (4, 30))
    per_pixel = (images.rgb[vi, ui].astype(np.float32) / 255.0 - images.colour_mean) / images.colour_std
    assert images.colour_at(vi, ui).dtype == np.float32
    assert np.array_equal(images.colour_at(vi, ui), per_pixel)
    flat = vi * images.W + ui
    for image in (images.depth_lo, images.mask, images.normals):
        assert np.array_equal(images.at(image, flat), image[vi, ui])


def test_direction_terms_classify_each_point_as_hand_computed():
    """Against a plane at z = 1 m and tau = 0.05 m: a point on it is consistent, one at 0.5 m in
    front is a violation, one at 2 m behind is occluded, one projecting off the image is out."""
    dst = ViewImages(_flat_view(1.0))
    src = ViewImages(_flat_view(1.0))
    src.points = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.5], [0.0, 0.0, 2.0], [5.0, 0.0, 1.0]])
    src.point_colour = dst.colour_at(np.array([20, 20, 20, 20]), np.array([25, 25, 25, 25]))
    src.point_normal = np.tile([0.0, 0.0, -1.0], (4, 1))     # the plane's, facing the camera
    t = direction_terms(src, dst, np.eye(4)[None], tau=0.05)
    expected = {"consistent": 0.25, "violation": 0.25, "occluded": 0.25, "out_of_image": 0.25,
                "outside_mask": 0.0, "unknown": 0.0, "tight": 0.25,
                "normal": 1.0,       # the consistent point's normal is the plane's
                "residual": 0.0,     # and it lies on the plane
                "explained": 1.0 / dst.mask_cells.sum(),    # one point explains one cell of the mask
                "facing": 0.75,      # every normal faces the camera; the point off the image is not seen
                "self_occluded": 0.0}    # the occluded point faces the camera: an occluder hides it
    for name, value in expected.items():
        assert t[name][0] == pytest.approx(value), name
    assert t["colour"][0] == pytest.approx(1.0)             # the consistent point sees its own colour
    tilted = rotation_about(np.array([0.0, 0.0, 1.0]), rotation_matrix([0, 1, 0], 60.0))
    src.points = np.array([[0.0, 0.0, 1.0]])
    src.point_colour, src.point_normal = src.point_colour[:1], src.point_normal[:1]
    t = direction_terms(src, dst, tilted[None], tau=0.05)
    assert t["consistent"][0] == 1.0 and t["residual"][0] == pytest.approx(0.0)   # the point stays ...
    assert t["normal"][0] == pytest.approx(np.cos(np.deg2rad(60.0)))   # ... its normal turns by 60 deg


def test_depth_normals_of_planes_are_exact_and_face_the_camera():
    """A plane z = 1 + 0.5 x (camera frame) has the normal (0.5, 0, -1) / |.| towards the camera;
    pixels next to missing depth or an occluding step get none."""
    H, W = 40, 50
    K = np.array([[60.0, 0, 25.0], [0, 60.0, 20.0], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W].astype(float)
    # the depth of the ray through (u, v) on the plane z = 1 + 0.5 x, x = (u - cx) z / fx
    depth = 1.0 / (1.0 - 0.5 * (u - K[0, 2]) / K[0, 0])
    depth[:5, :] = 3.0                                       # a step at the top
    depth[:, 45:] = 0.0                                      # missing depth on the right
    n = depth_normals(depth.astype(np.float32), K, stride=2)
    expected = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])
    np.testing.assert_allclose(n[20, 10:40], np.tile(expected, (30, 1)), atol=1e-4)
    assert np.all(n[:, 43:] == 0) and np.all(n[3:7, 20] == 0)   # next to missing depth, across the step
    assert np.all(n[0:2] == 0) and np.all(n[:, :2] == 0)       # the border lacks neighbours


def test_poses_are_inverted_exactly_and_bad_poses_are_input_errors(scene):
    rng = np.random.default_rng(0)
    Ts = np.stack([make_transform(rotation_matrix(rng.normal(size=3), a), rng.normal(size=3)) for a in (10, 95, 170)])
    assert np.allclose(invert_many(Ts), np.linalg.inv(Ts))
    qv, rv = prepare_pair(scene["q"], scene["r"])
    verifier = PoseVerifier(qv, rv)
    with pytest.raises(regtool.InputError, match="poses"):
        verifier.terms(np.eye(4))
    with pytest.raises(regtool.InputError, match="poses"):
        verifier.terms(np.full((1, 4, 4), np.nan))


def test_learned_scorer_round_trips_and_ranks_by_its_weights():
    terms = {"q2r_consistent": np.array([0.2, 0.9]), "r2q_consistent": np.array([0.1, 0.8]),
             "fitness": np.zeros(2), "coverage": np.zeros(2)}
    s = LinearScorer(["q2r_consistent", "r2q_consistent"], [0.5, 0.5], [0.1, 0.1], [1.0, 2.0], -1.0)
    expected = -1.0 + (terms["q2r_consistent"] - 0.5) / 0.1 + 2 * (terms["r2q_consistent"] - 0.5) / 0.1
    assert np.allclose(s(terms), expected)
    back = scorer_from_dict(s.to_dict())
    assert np.allclose(back(terms), expected)
    with pytest.raises(regtool.InputError, match="features"):
        LinearScorer(["magic"], [0], [1], [1], 0)


def test_a_clipped_scorer_weighs_a_term_far_outside_its_fit_as_one_at_the_clip():
    """clip 3: q2r_unknown 15 std above the mean counts as 3 std (0.9 with weight 0.3), inside the
    clip as it is; the clip survives JSON and an unclipped scorer has none."""
    terms = {"q2r_unknown": np.array([0.15, 0.02]), "q2r_consistent": np.zeros(2), "fitness": np.zeros(2),
             "coverage": np.zeros(2)}
    s = LinearScorer(["q2r_unknown"], [0.0], [0.01], [0.3], 0.0, clip=3.0)
    np.testing.assert_allclose(s(terms), [0.9, 0.6])
    back = scorer_from_dict(s.to_dict())
    np.testing.assert_allclose(back(terms), [0.9, 0.6])
    assert "clip" not in LinearScorer(["q2r_unknown"], [0.0], [0.01], [0.3], 0.0).to_dict()
    np.testing.assert_allclose(LinearScorer(["q2r_unknown"], [0.0], [0.01], [0.3], 0.0)(terms), [4.5, 0.6])
    with pytest.raises(regtool.InputError, match="clip"):
        LinearScorer(["q2r_unknown"], [0.0], [0.01], [0.3], 0.0, clip=0)


def test_a_method_with_its_own_calibration_gets_its_own_probability(tmp_path):
    """Shared map: score 0 -> 0.2, 1 -> 0.8; ppf's own: 0 -> 0.1, 1 -> 0.3. A pose ppf returned
    reads ppf's map, any other method's (or an unnamed pose) the shared one; both survive JSON."""
    shared = IsotonicCalibration(np.array([0.0, 1.0]), np.array([0.2, 0.8]))
    ppf = IsotonicCalibration(np.array([0.0, 1.0]), np.array([0.1, 0.3]))
    verifier = Verifier(HandScorer(), shared, method_calibrations={"ppf": ppf})
    path = tmp_path / "verifier.json"
    path.write_text(json.dumps(verifier.to_dict()))
    for v in (verifier, Verifier.load(path)):
        np.testing.assert_allclose(v.probability([0.5], "ppf"), [0.2])
        np.testing.assert_allclose(v.probability([0.5], "vfm_fpfh"), [0.5])
        np.testing.assert_allclose(v.probability([0.5]), [0.5])


def test_shipped_verifier_gives_a_calibrated_probability_and_json_terms(scene):
    verifier = Verifier.load()
    assert verifier.calibration is not None
    qv, rv = prepare_pair(scene["q"], scene["r"])
    p, terms = verify_pose(qv, rv, scene["T_gt"])
    assert 0.0 <= p <= 1.0 and isinstance(terms["score"], float)
    p_flip, _ = verify_pose(qv, rv, scene["T_gt"] @ rotation_about(qv.centre, rotation_matrix([0, 0, 1], 180.0)))
    assert p >= p_flip


def test_register_verifies_every_result_and_a_list_of_methods_keeps_the_best_verified_pose(scene):
    single = regtool.register(scene["q"], scene["r"], method="ppf")
    assert set(single.info["verification"]) >= {"q2r_consistent", "r2q_violation", "score"}
    assert 0.0 <= single.confidence <= 1.0 and "backend_confidence" in single.info
    both = regtool.register(scene["q"], scene["r"], method=["icp", "ppf"])
    cands = both.info["candidates"]
    assert set(cands) == {"icp", "ppf"}
    assert both.method == max(cands, key=lambda n: cands[n]["score"])
    assert both.info["verification"]["score"] == pytest.approx(cands[both.method]["score"])
    with pytest.raises(regtool.InputError, match="method"):
        regtool.register(scene["q"], scene["r"], method=["ppf", "ppf"])
    with pytest.raises(regtool.InputError, match="options"):
        regtool.register(scene["q"], scene["r"], method=["icp", "ppf"], voxel_rel=0.1)


def test_verifier_and_api_import_without_torch():
    code = "import sys, regtool.verify, regtool.api; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_calibration_lives_beside_the_verifier_and_eval_reexports_it():
    import regtool.eval.calibration as eval_cal
    import regtool.verify.calibration as verify_cal

    assert eval_cal.IsotonicCalibration is verify_cal.IsotonicCalibration
    assert eval_cal.fit_isotonic is verify_cal.fit_isotonic


def test_compact_calibration_is_the_same_function():
    from regtool.verify import fit_isotonic

    rng = np.random.default_rng(3)
    scores = rng.normal(size=300)
    cal = fit_isotonic(scores, rng.random(300) < 1 / (1 + np.exp(-2 * scores)))
    small = cal.compact()
    assert len(small.x) < len(cal.x)
    grid = np.linspace(-4, 4, 2001)
    assert np.allclose(small(grid), cal(grid))


def test_the_verifier_of_a_pair_is_built_once_and_scores_as_a_fresh_one(scene):
    qv, rv = prepare_pair(scene["q"], scene["r"])
    Ts = np.stack([scene["T_gt"], scene["T_gt"] @ rotation_about(qv.centre, rotation_matrix([0, 1, 0], 30.0))])
    kept = PoseVerifier.of_pair(qv, rv)
    assert PoseVerifier.of_pair(qv, rv) is kept
    assert PoseVerifier.of_pair(qv, rv, tau_rel=0.05) is not kept          # other settings: its own
    fresh = PoseVerifier(qv, rv).terms(Ts)
    assert all(np.array_equal(kept.terms(Ts)[k], fresh[k]) for k in fresh)
    qv2, rv2 = prepare_pair(scene["q"], scene["r"])                           # other view objects
    assert PoseVerifier.of_pair(qv2, rv2) is not kept
    assert PoseVerifier.of_pair(qv2, rv2).ref is not kept.ref
    assert PoseVerifier.of_pair(qv, rv2).ref is PoseVerifier.of_pair(qv2, rv2).ref   # images kept per view



def test_the_terms_shared_between_two_threads_equal_those_computed_on_one(scene, monkeypatch):
    import regtool.verify.render_compare as render_compare

    qv, rv = prepare_pair(scene["q"], scene["r"])
    Ts = np.stack([scene["T_gt"] @ rotation_about(qv.centre, rotation_matrix([0, 1, 0], a)) for a in (0, 10, 40, 90)])
    shared = PoseVerifier(qv, rv).terms(Ts)
    monkeypatch.setattr(render_compare, "TERMS_ON_TWO_THREADS", False)
    alone = PoseVerifier(qv, rv).terms(Ts)
    assert list(shared) == list(alone)
    assert all(np.array_equal(shared[k], alone[k]) for k in alone)

def test_a_view_s_normals_on_its_mask_are_those_of_the_whole_depth_image(scene):
    """ViewImages computes normals only around the mask; on the mask they equal depth_normals of
    the whole image at the same stride."""
    qv, _ = prepare_pair(scene["q"], scene["r"])
    images = ViewImages(qv)
    stride = max(2, int(round(NORMAL_STRIDE_CELLS * images.cell)))
    whole = depth_normals(images.depth, images.K, stride)
    assert np.abs(images.normals[images.mask]).sum() > 0
    np.testing.assert_array_equal(images.normals[images.mask], whole[images.mask])


def test_the_extended_terms_are_computed_only_for_a_verifier_that_reads_them(scene):
    """PoseVerifier(extended=False) gives every other term unchanged; a verifier reads the extended
    terms only where one of its scorers names one."""
    from regtool.verify.render_compare import EXTENDED_TERM_NAMES, TERM_NAMES

    qv, rv = prepare_pair(scene["q"], scene["r"])
    Ts = np.stack([scene["T_gt"], scene["T_gt"] @ rotation_about(qv.centre, rotation_matrix([0, 1, 0], 20.0))])
    full = PoseVerifier(qv, rv).terms(Ts)
    base = PoseVerifier(qv, rv, extended=False).terms(Ts)
    assert set(full) == set(TERM_NAMES) and set(base) == set(TERM_NAMES) - set(EXTENDED_TERM_NAMES)
    for name in base:
        np.testing.assert_array_equal(base[name], full[name])
    assert full["q2r_normal"][0] > full["q2r_normal"][1]         # the turned pose tilts the normals
    reads_normals = Verifier(LinearScorer(["q2r_normal"], [0.0], [1.0], [1.0], 0.0))
    assert reads_normals.extended_terms and not HAND.extended_terms
    _, terms = score_poses(qv, rv, Ts, reads_normals)
    assert "q2r_normal" in terms
    _, terms = score_poses(qv, rv, Ts, HAND)
    assert "q2r_normal" not in terms


def test_the_visible_overlap_is_one_for_a_view_against_itself_and_zero_for_a_surface_turned_away():
    """A plane at 1 m against itself: the identity keeps every normal facing the other camera
    (facing 1); turned 180 deg about its own centre the plane lies where it was (consistent, which
    the classes cannot tell from right) but faces away (facing 0); pushed 0.5 m back as well, every
    point is hidden, by the object itself (self_occluded); pushed back unturned, by an occluder."""
    view = _flat_view(1.0)
    src, dst = ViewImages(view), ViewImages(view)
    with_normal = (np.abs(src.point_normal).sum(axis=1) > 0).mean()
    assert with_normal > 0.5
    turned = rotation_about(np.array([0.0, 0.0, 1.0]), rotation_matrix([0, 1, 0], 180.0))
    back = make_transform(np.eye(3), [0.0, 0.0, 0.5])
    t = direction_terms(src, dst, np.stack([np.eye(4), turned, back @ turned, back]), tau=0.05)
    np.testing.assert_allclose(t["facing"], [1.0, 0.0, 0.0, 1.0])
    assert t["consistent"][1] > 0.9                          # the turned plane still agrees in depth
    np.testing.assert_allclose(t["occluded"][2:], [1.0, 1.0])
    np.testing.assert_allclose(t["self_occluded"], [0.0, 0.0, with_normal, 0.0])


def test_the_visible_overlap_of_a_wide_turn_is_below_that_of_the_true_pose(scene):
    """On the rendered scene: the true pose (35 deg) keeps most of each view's surface facing the
    other camera; the same pose turned 180 deg about the query's vertical axis turns most of it away."""
    qv, rv = prepare_pair(scene["q"], scene["r"])
    away = scene["T_gt"] @ rotation_about(qv.centre, rotation_matrix([0, 1, 0], 180.0))
    t = PoseVerifier(qv, rv).terms(np.stack([scene["T_gt"], away]))
    for d in ("q2r", "r2q"):
        assert t[f"{d}_facing"][0] > 0.8 and t[f"{d}_facing"][1] < 0.4
        assert t[f"{d}_self_occluded"][1] > t[f"{d}_self_occluded"][0] + 0.2


def test_the_early_stop_reads_its_own_verifier_and_survives_json(tmp_path):
    """A verifier with an early_stop block: its in-set probability is its own consensus map's,
    the early stop's (``stop_probability``) the block's; both load back from JSON, and a block
    that reads an extended term makes the verifier compute them."""
    consensus = {"mode_mass": 1.0, "margin": 0.0, "sources": 1.0}
    terms = {"q2r_normal": np.array([0.5]), "fitness": np.zeros(1), "coverage": np.zeros(1)}
    line = IsotonicCalibration(np.array([-3.0, 2.0]), np.array([0.0, 1.0]))
    constant = IsotonicCalibration(np.array([-1e9, 1e9]), np.array([0.2, 0.2]))
    reads_normal = LinearScorer(["q2r_normal", "mode_mass"], [0, 0], [1, 1], [4.0, 1.0], -3.0)
    old = Verifier(HandScorer(), constant, None, reads_normal, constant)
    new = Verifier(HandScorer(), line, None, reads_normal, line, early_stop=old)
    path = tmp_path / "verifier.json"
    path.write_text(json.dumps(new.to_dict()))
    for v in (new, Verifier.load(path)):
        assert v.probability_in_set(terms, consensus) == pytest.approx(0.6)
        assert v.stop_probability(terms, consensus) == pytest.approx(0.2)
        assert v.early_stop.stop_probability(terms, consensus) == pytest.approx(0.2)
    assert Verifier(HandScorer(), line, early_stop=old).extended_terms
    assert new.extended_terms and not new.extended_per_candidate    # the pick's terms only
    nested = new.to_dict()
    nested["early_stop"]["early_stop"] = dict(nested["early_stop"])
    (tmp_path / "nested.json").write_text(json.dumps(nested))
    with pytest.raises(regtool.InputError, match="early_stop"):
        Verifier.load(tmp_path / "nested.json")


def test_the_shipped_confidence_refit_keeps_the_poses_of_its_early_stop_verifier(tmp_path):
    """regtool/weights/verifier.json: cvsi's confidence (consensus scorer) was refitted on the
    default's returns (examples/refit_confidence.sh), reading the visible overlap of the pick only,
    with the verifier it replaced kept as its early_stop block. cvsi returns the same poses with
    it as with that earlier verifier (its selection and early_stop block as a verifier of its
    own) on rendered real-reference pairs, the overlap terms in its verification."""
    from regtool.data.pairs import generate_pairs
    from regtool.verify.scoring import DEFAULT_VERIFIER

    shipped = json.loads(DEFAULT_VERIFIER.read_text())
    verifier = Verifier.load(DEFAULT_VERIFIER)
    assert verifier.early_stop is not None and verifier.extended_terms and not verifier.extended_per_candidate
    assert "q2r_facing" in verifier.consensus_scorer.features
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"selection": shipped["selection"], **shipped["early_stop"]}))
    for pair in generate_pairs("real-reference", 2, seed=11):
        default = regtool.register(pair.query, pair.ref, method="cvsi")
        before = regtool.register(pair.query, pair.ref, method="cvsi", verifier=str(earlier))
        np.testing.assert_array_equal(default.transformation, before.transformation)
        assert default.info["pool_run"] == before.info["pool_run"]
        assert "q2r_facing" in default.info["verification"] and "q2r_facing" not in before.info["verification"]
        assert 0.0 <= default.confidence <= 1.0
