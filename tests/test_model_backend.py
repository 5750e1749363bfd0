"""Backend "cvsi" behind regtool.register, with a randomly initialised tiny checkpoint."""
import dataclasses

import numpy as np
import pytest
import torch

import regtool
from regtool.backends import cvsi as cvsi_backend
from regtool.backends.cvsi import CVSIRegistrar
from regtool.geometry.se3 import make_transform, random_rotation
from regtool.models.config import ModelConfig
from regtool.models.model import build_model, save_checkpoint
from tests._model_fixtures import one_thread  # noqa: F401 (fixture)
from tests.conftest import make_box_depth

pytestmark = pytest.mark.usefixtures("one_thread")

STAGES = ("backbone", "cvsi", "decoder", "hypotheses", "fine", "total")


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    return str(save_checkpoint(tmp_path_factory.mktemp("cvsi") / "tiny.pt", build_model("tiny")))


def _box_obs(T_m2c, seed):
    depth, mask, K = make_box_depth(T_m2c)
    rgb = np.random.default_rng(seed).integers(0, 255, depth.shape + (3,), dtype=np.uint8)
    return regtool.Observation(rgb=rgb, depth=depth.astype(np.float32), K=K, mask=mask, depth_scale=1.0)


@pytest.fixture(scope="module")
def box_pair():
    rng = np.random.default_rng(0)
    T_q = make_transform(random_rotation(rng, 30, 20), [0.0, 0.0, 0.6])
    T_r = make_transform(random_rotation(rng, 30, 20), [0.01, 0.0, 0.62])
    from regtool.data.pairs import Pair

    return Pair("box", _box_obs(T_q, 1), _box_obs(T_r, 2), T_q, T_r, "box", rng.normal(size=(50, 3)) * 0.03,
                0.1, np.eye(4)[None], None, "view-pairs", 30.0, query_visib_mask=None)


def test_register_cvsi_returns_a_rigid_pose_with_stage_timings(tiny_weights, box_pair):
    res = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights)
    T = res.transformation
    assert T.shape == (4, 4) and np.all(np.isfinite(T))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5) and np.linalg.det(T[:3, :3]) > 0
    assert 0.0 <= res.confidence <= 1.0 and res.method == "cvsi"
    assert all(k in res.timings for k in STAGES)
    if len(res.correspondences):
        assert res.correspondences[:, 0].max() < len(res.query_points)
        assert res.correspondences[:, 1].max() < len(res.ref_points)


def test_output_ignores_every_ground_truth_field(tiny_weights, box_pair):
    first = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, seed=3)
    changed = dataclasses.replace(
        box_pair, T_query_m2c=np.eye(4), T_ref_m2c=make_transform(np.eye(3), [1, 2, 3]),
        model_points=np.zeros((5, 3)), diameter=9.0, symmetries=np.stack([np.eye(4)] * 3),
        rotation_deg=0.0, query_visib_mask=np.zeros(box_pair.query.depth.shape, bool), obj_id="other")
    second = regtool.register(changed.query, changed.ref, method="cvsi", weights=tiny_weights, seed=3)
    assert np.array_equal(first.transformation, second.transformation)
    assert first.confidence == second.confidence


def test_model_inference_does_not_read_ground_truth_fields():
    from tests._model_fixtures import synthetic_pair_batch

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny")
    model = build_model(cfg).eval()
    batch = synthetic_pair_batch(cfg)
    inputs_only = {k: v for k, v in batch.items() if k.startswith(("tokens", "pts", "uv"))}
    garbage = dict(inputs_only, T_ref_from_query=torch.eye(4)[None] * 5, rac_centre=torch.ones(1, 3),
                   rac_scale=torch.ones(1), visible_c_q=torch.zeros(1, cfg.n_coarse, dtype=torch.bool),
                   T_ref_from_query_sym=torch.zeros(1, 2, 4, 4))
    with torch.inference_mode():
        a, b = model(inputs_only, seed=1), model(garbage, seed=1)
    assert torch.equal(a["T"], b["T"]) and torch.equal(a["confidence"], b["confidence"])


def test_same_seed_gives_the_same_result(tiny_weights, box_pair):
    a = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, seed=5)
    b = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, seed=5)
    assert np.array_equal(a.transformation, b.transformation)


def test_reference_encoding_is_reused_and_batched_queries_match_single_ones(tiny_weights, box_pair):
    reg = CVSIRegistrar(tiny_weights)
    ref_enc = reg.encode_reference(box_pair.ref)
    queries = [box_pair.query, box_pair.ref, box_pair.query]
    batched = reg.register_many(queries, ref_enc, batch_size=3)
    single = [reg.register_many([q], ref_enc)[0] for q in queries]
    assert len(batched) == 3
    for a, b in zip(batched, single):
        assert np.allclose(a.transformation, b.transformation, atol=1e-4)
    via_api = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, pool=None)
    assert np.allclose(via_api.transformation, single[0].transformation, atol=1e-4)


def test_missing_weights_is_an_input_error_naming_the_option(monkeypatch, box_pair, tmp_path):
    monkeypatch.setattr(cvsi_backend, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    with pytest.raises(regtool.InputError, match="weights=PATH"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi")
    with pytest.raises(regtool.InputError, match="does not exist"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=str(tmp_path / "x.pt"))


def test_bad_device_is_an_input_error(tiny_weights, box_pair):
    with pytest.raises(regtool.InputError, match="device"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, device="tpu")


def test_pool_keeps_the_better_fitting_candidate_and_learned_only_is_available(tiny_weights, box_pair):
    """With an untrained tiny model the training-free candidate fits better and wins; with
    pool=None the learned pose is returned alone (its value recorded as T_learned otherwise)."""
    pooled = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights)
    learned = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, pool=None)
    scores = pooled.info["pool_scores"]
    assert pooled.info["pool_winner"] == max(scores, key=scores.get)
    assert np.allclose(pooled.info["T_learned"], learned.transformation)
    assert "pool_winner" not in learned.info
    several = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights,
                               pool=["vfm_fpfh", "ppf"])
    scores = several.info["pool_scores"]
    assert set(scores) == {"learned", "vfm_fpfh", "ppf"} and several.info["pool_winner"] == max(scores, key=scores.get)
    for bad in ("magic", ["ppf", "ppf"], ["icp"]):
        with pytest.raises(regtool.InputError, match="pool"):
            regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, pool=bad)


def _write_calibration(path, p_cvsi, p_vfm):
    """Constant calibrations: every raw confidence maps to p."""
    import json

    path.write_text(json.dumps({"cvsi": {"x": [0.0, 1.0], "y": [p_cvsi, p_cvsi]},
                                "vfm_fpfh": {"x": [0.0, 1.0], "y": [p_vfm, p_vfm]}}))
    return str(path)


@pytest.mark.parametrize("p_cvsi, p_vfm, chosen", [(0.9, 0.95, "cvsi"), (0.2, 0.6, "vfm_fpfh"), (0.3, 0.1, "cvsi")])
def test_auto_falls_back_only_when_the_calibrated_cvsi_confidence_is_low(tiny_weights, box_pair, tmp_path,
                                                                       p_cvsi, p_vfm, chosen):
    cal = _write_calibration(tmp_path / "cal.json", p_cvsi, p_vfm)
    res = regtool.register(box_pair.query, box_pair.ref, method="auto", weights=tiny_weights, calibration=cal)
    assert res.info["chosen"] == chosen
    assert res.confidence == pytest.approx(max(p_cvsi, p_vfm) if chosen == "vfm_fpfh" else p_cvsi)
    assert ("p_vfm_fpfh" in res.info) == (p_cvsi < 0.5)


def test_auto_calibrated_on_fitness_reads_the_fitness_of_the_pose(tiny_weights, box_pair, tmp_path):
    """An identity calibration of the fitness feature: p_cvsi is the fitness of the learned pose
    at 2% of the reference extent, as register() reports it when auto keeps that pose."""
    import json

    identity = {"feature": "fitness", "x": [0.0, 1.0], "y": [0.0, 1.0]}
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({"cvsi": identity, "vfm_fpfh": identity}))
    res = regtool.register(box_pair.query, box_pair.ref, method="auto", weights=tiny_weights, calibration=str(path),
                           fallback_below=0.0)
    assert res.info["chosen"] == "cvsi" and res.info["p_cvsi"] == pytest.approx(res.fitness)
    path.write_text(json.dumps({"cvsi": {**identity, "feature": "magic"}, "vfm_fpfh": identity}))
    with pytest.raises(regtool.InputError, match="feature"):
        regtool.register(box_pair.query, box_pair.ref, method="auto", weights=tiny_weights, calibration=str(path))


def test_auto_without_a_calibration_file_is_an_input_error(tiny_weights, box_pair, tmp_path):
    with pytest.raises(regtool.InputError, match="calibration"):
        regtool.register(box_pair.query, box_pair.ref, method="auto", weights=tiny_weights,
                         calibration=str(tmp_path / "none.json"))


def test_verification_keeps_the_candidate_of_highest_fitness(box_pair, tmp_path):
    """verify=K scores K distinct learned hypotheses on the dense clouds and keeps the best
    fitting one; verify=1 returns the model's own best hypothesis (a coarse-only model, as shipped)."""
    from regtool.api import FitScorer
    from regtool.preprocess import prepare_pair

    torch.manual_seed(0)
    coarse_only = build_model(ModelConfig.preset("tiny").replace(use_fine=False))
    tiny_weights = str(save_checkpoint(tmp_path / "coarse.pt", coarse_only))

    own = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, pool=None, verify=1)
    assert np.allclose(own.transformation, own.info["T_coarse"])
    verified = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, pool=None,
                                verify=16)
    fits = verified.info["candidate_fitness"]
    assert len(fits) == 16 and verified.info["verified_candidate"] == int(np.argmax(fits))
    q, r = prepare_pair(box_pair.query, box_pair.ref)
    scorer = FitScorer(q, r, 0.03 * r.extent)
    assert scorer(verified.transformation)[0] >= scorer(own.transformation)[0] - 0.02   # 1000-point subset
    with pytest.raises(regtool.InputError, match="verify"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, verify=0)


def test_verification_finds_the_true_pose_among_wrong_candidates(tiny_weights, box_pair):
    """Candidates: two wrong poses, then the ground-truth one: verification picks index 2."""
    from regtool.geometry.se3 import invert_transform
    from regtool.preprocess import prepare_pair

    q, r = prepare_pair(box_pair.query, box_pair.ref)
    T_true = box_pair.T_ref_m2c @ invert_transform(box_pair.T_query_m2c)
    wrong = [make_transform(random_rotation(np.random.default_rng(k), 60, 50), T_true[:3, 3] + 0.02) for k in (1, 2)]
    out = {"coarse_candidates": torch.tensor(np.stack(wrong + [T_true]))[None]}
    pick, fits = CVSIRegistrar(tiny_weights, verify=3)._verify(0, out, q, r)
    assert pick == 2 and fits[2] > 0.9
