"""The "real-reference" protocol (two real-like captures, 0-180 deg, random-axis and resting turns),
the per-capture sensor effects it turns on, and the defaults that keep every older protocol's pairs
as they were."""
import argparse
from dataclasses import replace

import numpy as np
import pytest

from regtool._o3d import o3d
from regtool.data.pairs import (PROTOCOLS, Protocol, _protocol_code, object_pool, render_pair,
                                resting_up_axes, sample_resting_pair, sample_rotation_pair, turn_kind)
from regtool.data.scene import SceneConfig
from regtool.data.sensor import SensorConfig, _has_per_capture, apply_depth_effects
from regtool.geometry import transform_points
from regtool.preprocess import backproject

SMALL = SceneConfig(width=160, height=120)
RR = PROTOCOLS["real-reference"]
# the same geometry (views are rendered before any sensor draw) with the caller's sensor and gt masks
PLAIN = replace(RR, query_mask="gt", ref_mask="gt", query_sensor="default", ref_sensor="default")


@pytest.fixture(scope="module")
def pools():
    return object_pool("val", range(3)), object_pool("val", range(3, 6), detect_symmetry=False)


def _pair(pools, index, protocol=RR, sensor=None, scene=SMALL):
    return render_pair(index, protocol, pools[0], pools[1], 0, scene, sensor or SensorConfig(), write_meshes=False)


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _distance_to_mesh(asset, T_m2c, pts):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(asset.transformed_vertices(T_m2c).astype(np.float32)),
                        o3d.core.Tensor(asset.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


# ----------------------------------------------------------------- older protocols unchanged
def test_new_protocol_fields_default_to_the_old_behaviour():
    p = Protocol("any")
    assert (p.ref_mask, p.ref_sensor, p.turn) == ("gt", "default", "random")
    for name in ("view-pairs", "challenging", "mild", "first-frame", "real-like"):
        proto = PROTOCOLS[name]
        assert (proto.ref_mask, proto.ref_sensor, proto.turn) == ("gt", "default", "random"), name
    assert PROTOCOLS["real-like"].query_sensor == "real-like"
    assert [_protocol_code(n) for n in ("challenging", "first-frame", "mild", "view-pairs", "real-like")] == [0, 1, 2, 3, 4]
    assert _protocol_code("real-reference") == 5
    # the per-capture effects are off in the default and real-like sensors (the real-like protocol's query)
    assert not _has_per_capture(SensorConfig()) and not _has_per_capture(SensorConfig.real_like())
    assert _has_per_capture(SensorConfig.real_capture())


def test_older_protocols_keep_their_reference_and_meta(pools):
    vp = _pair(pools, 0, "view-pairs", SensorConfig.clean())
    assert "turn" not in vp.meta and "ref_bleed_px" not in vp.meta
    assert vp.ref.depth.dtype == np.float32            # the caller's (clean) sensor on the reference
    rl = _pair(pools, 1, "real-like")
    assert "turn" not in rl.meta and "ref_bleed_px" not in rl.meta and "bleed_px" in rl.meta


# ------------------------------------------------------------------------- ground truth
@pytest.mark.parametrize("index", [0, 1])   # 0: a random-axis turn, 1: a resting turn
def test_gt_maps_each_view_depth_onto_the_other_views_mesh(pools, index):
    p = _pair(pools, index, PLAIN, SensorConfig.clean())
    assert p.meta["turn"] == ("random", "resting")[index]
    asset = pools[0][index % 3]
    pts_q, _ = backproject(p.query.depth_m, p.query.K, p.query_visib_mask & (p.query.depth_m > 0))
    assert _distance_to_mesh(asset, p.T_ref_m2c, transform_points(p.T_ref_from_query, pts_q)).max() < 1e-4
    pts_r, _ = backproject(p.ref.depth_m, p.ref.K, p.ref.mask & (p.ref.depth_m > 0))
    T_query_from_ref = np.linalg.inv(p.T_ref_from_query)
    assert _distance_to_mesh(asset, p.T_query_m2c, transform_points(T_query_from_ref, pts_r)).max() < 1e-4


def test_gt_holds_on_the_real_like_depth_of_both_views_up_to_its_noise(pools):
    import cv2

    for index in (2, 3):
        p = _pair(pools, index)
        asset = pools[0][index % 3]
        inner = cv2.erode(p.query_visib_mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0   # off the rim
        pts_q, _ = backproject(p.query.depth_m, p.query.K, inner & (p.query.depth_m > 0))
        d = _distance_to_mesh(asset, p.T_ref_m2c, transform_points(p.T_ref_from_query, pts_q))
        assert np.median(d) < 0.006 and np.mean(d < 0.02) > 0.8, (np.median(d), np.mean(d < 0.02))


# ------------------------------------------------------------------------- rotations, turns
def test_rotations_cover_0_to_180_degrees_for_both_turn_kinds(pools):
    rng = np.random.default_rng(0)
    asset = pools[0][0]
    syms = np.eye(4)[None]
    random_angles = [sample_rotation_pair(rng, syms, RR.angle_range)[2] for _ in range(180)]
    resting_angles = [sample_resting_pair(rng, asset, syms, SMALL, RR.angle_range)["angle"] for _ in range(180)]
    for angles in (random_angles, resting_angles):
        counts = np.histogram(angles, bins=np.arange(0, 181, 10))[0]
        assert counts.min() >= 2 and counts.max() <= 25, counts   # 10 expected per bin
    pairs = [_pair(pools, i) for i in range(8)]
    kinds = [p.meta["turn"] for p in pairs]
    assert kinds.count("random") == kinds.count("resting") == 4
    assert max(p.rotation_deg for p in pairs) > 100


def test_turn_kinds_alternate_so_every_object_gets_both():
    for n_targets in (1, 2, 3, 10):
        kinds = [turn_kind(RR, i, n_targets) for i in range(2 * n_targets)]
        assert kinds.count("resting") == n_targets
        for k in range(n_targets):   # object k: pairs k and n_targets + k
            assert {kinds[k], kinds[n_targets + k]} == {"random", "resting"}
    assert turn_kind(PROTOCOLS["view-pairs"], 1, 3) == "random"


def test_resting_faces_of_a_box_are_its_six_sides():
    from regtool.data.asset import MeshAsset

    mesh = o3d.geometry.TriangleMesh.create_box(0.1, 0.2, 0.3)
    mesh.translate(-mesh.get_center())
    box = MeshAsset(obj_id="box", vertices=np.asarray(mesh.vertices), triangles=np.asarray(mesh.triangles))
    ups, p = resting_up_axes(box)
    assert len(ups) == 6 and p.sum() == pytest.approx(1.0)
    big = ups[np.argmax(p)]
    assert abs(big[0]) == pytest.approx(1.0)   # the largest faces (0.2 x 0.3, normal x) are the likeliest
    assert p.max() == pytest.approx(0.06 / (2 * (0.02 + 0.03 + 0.06)))


def _table_normal_from_depth(obs, object_mask):
    """The table plane's unit normal fitted to the depth outside the object, pointing to the camera."""
    pts, _ = backproject(obs.depth_m, obs.K, ~object_mask & (obs.depth_m > 0))   # no clutter: the table
    centre = pts.mean(axis=0)
    n = np.linalg.svd(pts - centre, full_matrices=False)[2][2]
    assert np.abs((pts - centre) @ n).max() < 1e-3        # a plane
    return n if n @ centre < 0 else -n


def test_resting_turns_keep_the_objects_up_axis_in_the_model_frame(pools):
    """Measured from the rendered depth: the table normal of each view, taken to the model frame,
    is the same axis in both views (and the object touches the table); a random turn's is not."""
    bare = replace(PLAIN, n_distractors=(0, 0))
    ups = {}
    for index in (1, 3, 0):
        p = _pair(pools, index, bare, SensorConfig.clean())
        n_q = _table_normal_from_depth(p.query, p.meta["query_mask_amodal"])
        n_r = _table_normal_from_depth(p.ref, p.meta["ref_mask_amodal"])
        up_q, up_r = p.T_query_m2c[:3, :3].T @ n_q, p.T_ref_m2c[:3, :3].T @ n_r
        ups[index] = (p.meta["turn"], _angle_deg(up_q, up_r))
        if p.meta["turn"] == "resting":
            assert _angle_deg(up_q, p.meta["up_model"]) < 2.0 and _angle_deg(up_r, p.meta["up_model"]) < 2.0
            assert _angle_deg(n_q, p.meta["query_table_normal"]) < 2.0
            # each camera at its own elevation: the table normals differ in the camera frames
            assert _angle_deg(p.meta["query_table_normal"], p.meta["ref_table_normal"]) > 0.5
    assert ups[1][0] == ups[3][0] == "resting" and ups[1][1] < 2.0 and ups[3][1] < 2.0
    assert ups[0][0] == "random" and ups[0][1] > 5.0


# ------------------------------------------------------------------------- depth artefacts
def _stats(obs, clean, mask, lag=4):
    """Missing-depth fraction inside mask, and the residual against the clean depth 4 px or more
    inside it: its correlation ``lag`` px apart (a smooth per-capture distortion) and |median| (mm)."""
    import cv2

    inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    valid = inner & (obs.depth_m > 0) & (clean.depth_m > 0)
    r = np.where(valid, obs.depth_m - clean.depth_m, np.nan)
    r = np.where(np.abs(r - np.nanmedian(r)) < 0.01, r, np.nan)    # drop edge outliers
    a, b = r[:, :-lag].ravel(), r[:, lag:].ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    corr = float(np.corrcoef(a[ok], b[ok])[0, 1]) if ok.sum() > 20 else np.nan
    return float(1 - (obs.depth_m[mask] > 0).mean()), corr, 1000 * abs(float(np.nanmedian(r)))


def test_both_views_have_real_like_artefacts_and_bleeding_masks(pools):
    scene = SceneConfig(width=320, height=240)
    real, default = {"q": [], "r": []}, {"q": [], "r": []}
    for index in range(4):
        rr = _pair(pools, index, RR, scene=scene)
        plain = _pair(pools, index, PLAIN, SensorConfig(), scene=scene)
        clean = _pair(pools, index, PLAIN, SensorConfig.clean(), scene=scene)
        for side, visib in (("q", clean.query_visib_mask), ("r", clean.ref.mask)):
            obs = rr.query if side == "q" else rr.ref
            assert obs.mask.sum() > visib.sum() and np.all(obs.mask[visib])   # the mask bleeds 1-3 px
            c_obs = clean.query if side == "q" else clean.ref
            p_obs = plain.query if side == "q" else plain.ref
            real[side].append(_stats(obs, c_obs, visib))
            default[side].append(_stats(p_obs, c_obs, visib))
        assert 1 <= rr.meta["bleed_px"] <= 3 and 1 <= rr.meta["ref_bleed_px"] <= 3
    for side in ("q", "r"):
        rs, ds = np.array(real[side]), np.array(default[side])
        assert rs[:, 0].mean() > ds[:, 0].mean() + 0.03, (side, rs[:, 0], ds[:, 0])   # more missing depth
        assert np.nanmean(rs[:, 1]) > np.nanmean(ds[:, 1]) + 0.15, (side, rs[:, 1], ds[:, 1])  # smooth residual
        assert rs[:, 2].mean() > ds[:, 2].mean(), (side, rs[:, 2], ds[:, 2])              # per-capture offset


# ------------------------------------------------------------------ per-capture sensor effects
def _plane(z=1.0, shape=(120, 160)):
    return np.full(shape, z, np.float32)


def _only(**kw):
    return replace(SensorConfig.clean(), **kw)


def test_depth_bias_is_one_offset_per_capture_with_the_configured_spread():
    cfg = _only(depth_bias_mm=2.0)
    offsets = []
    for s in range(60):
        d = apply_depth_effects(_plane(), np.random.default_rng(s), cfg) - 1.0
        assert np.ptp(d) < 1e-6          # one offset over the whole image
        offsets.append(1000 * float(d.mean()))
    assert 1.4 < np.std(offsets) < 2.6 and np.max(np.abs(offsets)) <= 6.0 + 1e-3


def test_depth_scale_error_grows_with_depth():
    cfg = _only(depth_scale_std=0.004)
    near = apply_depth_effects(_plane(0.5), np.random.default_rng(3), cfg) - 0.5
    far = apply_depth_effects(_plane(1.0), np.random.default_rng(3), cfg) - 1.0
    assert abs(far.mean()) > 1e-5 and far.mean() / near.mean() == pytest.approx(2.0, rel=1e-3)


def test_warp_is_a_smooth_field_of_the_configured_spread_and_keeps_missing_depth_missing():
    cfg = _only(warp_mm=(2.0, 2.0))
    depth = _plane()
    depth[:10] = 0
    d = apply_depth_effects(depth, np.random.default_rng(0), cfg)
    assert np.all(d[:10] == 0)
    r = d[10:] - 1.0
    assert 1000 * r.std() == pytest.approx(2.0, rel=0.25)
    corr = [np.corrcoef(r[:, :-lag].ravel(), r[:, lag:].ravel())[0, 1] for lag in (3, 10)]
    assert corr[0] > 0.95 and corr[1] > 0.6     # cells of 0.2 x 160 = 32 px


def test_per_capture_effects_off_draw_nothing():
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    a = apply_depth_effects(_plane(), rng_a, SensorConfig.real_like())
    b = apply_depth_effects(_plane(), rng_b, replace(SensorConfig.real_like(), depth_bias_mm=0.0, warp_mm=(0.0, 0.0)))
    np.testing.assert_array_equal(a, b)
    assert rng_a.uniform() == rng_b.uniform()


# ------------------------------------------------------------------------------ entry points
def test_render_and_bench_accept_the_protocol_name():
    from regtool.data.cli import add_arguments
    from regtool.data.pairs import load_pairs

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--out", "x", "--protocol", "real-reference"]).protocol == "real-reference"
    (pair,) = load_pairs("real-reference", n_pairs=1, seed=0)
    assert pair.protocol == "real-reference" and pair.meta["turn"] == "random" and pair.mesh_path
