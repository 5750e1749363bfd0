"""Backend "cvsi" behind regtool.register, with a randomly initialised tiny checkpoint."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import regtool
from regtool.backends import cvsi as cvsi_backend, registry
from regtool.backends.cvsi import CVSIRegistrar
from regtool.geometry.se3 import make_transform, random_rotation
from regtool.models.config import ModelConfig
from regtool.models.model import build_model, save_checkpoint
from tests._model_fixtures import one_thread  # noqa: F401 (fixture)
from tests.conftest import make_box_depth

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("one_thread")

STAGES = ("backbone", "cvsi", "decoder", "hypotheses", "fine", "total")


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    return str(save_checkpoint(tmp_path_factory.mktemp("cvsi") / "tiny.pt", build_model("tiny")))


@pytest.fixture(scope="module")
def coarse_weights(tmp_path_factory):
    """A coarse-only tiny model, as shipped: its distinct hypotheses compete in the selection."""
    torch.manual_seed(0)
    model = build_model(ModelConfig.preset("tiny").replace(use_fine=False))
    return str(save_checkpoint(tmp_path_factory.mktemp("cvsi") / "coarse.pt", model))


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
    from regtool.pipeline import register_encoded

    reg = CVSIRegistrar(tiny_weights)
    ref_enc = reg.encode_reference(box_pair.ref)
    queries = [box_pair.query, box_pair.ref, box_pair.query]
    batched = register_encoded(reg, queries, ref_enc, batch_size=3)
    single = [register_encoded(reg, [q], ref_enc)[0] for q in queries]
    assert len(batched) == 3
    for a, b in zip(batched, single):
        assert np.allclose(a.transformation, b.transformation, atol=1e-4)
    via_api = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, pool=None)
    assert np.allclose(via_api.transformation, single[0].transformation, atol=1e-4)


def test_missing_weights_is_an_input_error_naming_the_option(monkeypatch, box_pair, tmp_path):
    from regtool.backends import named_weights

    monkeypatch.setattr(named_weights, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    # an earlier test may have loaded the shipped weights into the cached default instance
    monkeypatch.setattr(registry, "_INSTANCES", {})
    with pytest.raises(regtool.InputError, match="weights=PATH"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi")
    with pytest.raises(regtool.InputError, match="does not exist"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=str(tmp_path / "x.pt"))


def test_bad_device_is_an_input_error(tiny_weights, box_pair):
    with pytest.raises(regtool.InputError, match="device"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=tiny_weights, device="tpu")


def test_pool_poses_join_the_selection_and_learned_only_is_available(coarse_weights, box_pair):
    """The pool backends' poses compete with the learned candidates by one selection score; with
    pool=None only the learned candidates compete, scored alike (the same numbers)."""
    pooled = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights,
                              stop_above=None, reverse=False)   # the pool always runs (no early stop)
    learned = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=None)
    names, total = pooled.info["selection_candidates"], pooled.info["selection_scores"]["total"]
    assert names[-2:] == ["vfm_fpfh", "ppf"] and pooled.info["selected"] == names[int(np.argmax(total))]
    assert all(n.startswith("learned_") for n in learned.info["selection_candidates"])
    n_learned = len(learned.info["selection_candidates"])
    assert np.allclose(total[:n_learned], learned.info["selection_scores"]["total"])
    assert max(total) >= max(learned.info["selection_scores"]["total"])
    if pooled.info["selected"].startswith("learned_"):
        assert np.allclose(pooled.transformation, learned.transformation)
    else:   # T_learned: the best-scored learned candidate as the model gave it, before refinement
        from regtool.api import _prepare

        views = _prepare(box_pair.query, box_pair.ref, True, "cvsi", None)
        best = int(learned.info["selected"].removeprefix("learned_"))
        model_pose = registry.get_backend("cvsi", {"weights": coarse_weights}).propose(*views, 0)[best].pose
        assert np.allclose(pooled.info["T_learned"], model_pose)
    several = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool="ppf",
                               stop_above=None)
    assert several.info["selection_candidates"][-1] == "ppf"
    for bad in ("magic", ["ppf", "ppf"], ["icp"]):
        with pytest.raises(regtool.InputError, match="pool"):
            regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=bad)


def test_reverse_candidates_are_the_swapped_pass_inverted_and_join_where_the_pool_runs(coarse_weights, box_pair,
                                                                                          tmp_path):
    """propose_reverse: the model with the roles swapped, each pose inverted (pose x swapped pose = I),
    points and correspondences swapped back, numbered on after the forward candidates; they join
    the selection just before the pool's poses where the pool runs, and not where it does not."""
    from regtool.api import _prepare

    backend = registry.get_backend("cvsi", {"weights": coarse_weights})
    query_view, ref_view = _prepare(box_pair.query, box_pair.ref, True, "cvsi", None)
    swapped = backend.propose(ref_view, query_view, 0)
    reverse = backend.propose_reverse(query_view, ref_view, 0, first_index=7)
    assert [c.source for c in reverse] == [f"learned_{7 + k}" for k in range(len(swapped))]
    for s, r in zip(swapped, reverse):
        np.testing.assert_allclose(r.pose @ s.pose, np.eye(4), atol=1e-9)
        np.testing.assert_array_equal(r.output.transformation, r.pose)
        np.testing.assert_array_equal(r.output.query_points, s.output.ref_points)
        np.testing.assert_array_equal(r.output.ref_points, s.output.query_points)
        np.testing.assert_array_equal(r.output.correspondences, s.output.correspondences[:, ::-1])
        assert r.output.info["reversed"] and not s.output.info.get("reversed", False)
    n_forward = len(backend.propose(query_view, ref_view, 0))
    kwargs = dict(method="cvsi", weights=coarse_weights, refine_top=0)     # poses as they came
    pooled = regtool.register(box_pair.query, box_pair.ref, stop_above=None, **kwargs)
    names = pooled.info["selection_candidates"]
    pool = [n for n in names if not n.startswith("learned_")]
    assert names == [f"learned_{k}" for k in range(n_forward + len(reverse))] + pool and "ppf" in pool
    np.testing.assert_allclose(pooled.info["selection_poses"][n_forward:n_forward + len(reverse)],
                               [r.pose for r in reverse], atol=1e-12)
    one_way = regtool.register(box_pair.query, box_pair.ref, stop_above=None, reverse=False, **kwargs)
    assert one_way.info["selection_candidates"] == [f"learned_{k}" for k in range(n_forward)] + pool
    sure = _write_verifier(tmp_path / "sure.json", (0.9, 0.9))      # the early stop: no pool, no reverse pass
    stopped = regtool.register(box_pair.query, box_pair.ref, verifier=sure, **kwargs)
    assert not stopped.info["pool_run"] and len(stopped.info["selection_candidates"]) == n_forward
    with pytest.raises(regtool.InputError, match="reverse"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, reverse="yes")


def _write_verifier(path, y):
    """A verifier JSON: the hand scorer, calibrated by the piecewise-linear map of scores -10 / 10
    to probabilities y = (y0, y1)."""
    import json

    path.write_text(json.dumps({"scorer": {"kind": "hand"}, "calibration": {"x": [-10.0, 10.0], "y": list(y)}}))
    return str(path)


@pytest.mark.parametrize("p, fallback_below", [(0.9, 0.5), (0.3, 0.5), (0.3, 0.0)])
def test_auto_runs_the_fallback_only_when_the_verified_probability_is_low(coarse_weights, box_pair, tmp_path,
                                                                        p, fallback_below):
    """A constant calibration: the learned pose gets probability p, so the fallback backends run
    iff p is below the threshold; then the highest selection score among all candidates wins."""
    cal = _write_verifier(tmp_path / "verifier.json", (p, p))
    res = regtool.register(box_pair.query, box_pair.ref, method="auto", weights=coarse_weights, calibration=cal,
                           fallback_below=fallback_below)
    assert res.info["p_cvsi"] == pytest.approx(p)
    ran = p < fallback_below
    assert res.info["fallback_run"] == ran
    names, total = res.info["selection_candidates"], np.array(res.info["selection_scores"]["total"])
    assert ("ppf" in names and "vfm_fpfh" in names) == ran
    best = names[int(np.argmax(total))]
    assert res.info["chosen"] == ("cvsi" if best.startswith("learned_") else best)


def test_an_early_stop_that_runs_the_pool_returns_the_always_pooled_selection(coarse_weights, box_pair, tmp_path):
    """Probability 0.3 for every pose: stop_above 0.5 runs the pool after the learned-only
    selection, and the result is that of stop_above=None, where the pool always runs."""
    cal = _write_verifier(tmp_path / "verifier.json", (0.3, 0.3))
    late = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, verifier=cal,
                            stop_above=0.5)
    always = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, verifier=cal,
                              stop_above=None)
    assert late.info["pool_run"] and late.info["p_learned"] == pytest.approx(0.3)
    np.testing.assert_array_equal(late.transformation, always.transformation)
    assert late.info["selection_candidates"] == always.info["selection_candidates"]
    assert late.info["selection_scores"] == always.info["selection_scores"]
    stopped = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, verifier=cal,
                               stop_above=0.3)
    assert not stopped.info["pool_run"] and "ppf" not in stopped.info["selection_candidates"]


def test_auto_keeps_the_pose_the_verifier_ranks_first(coarse_weights, box_pair, tmp_path):
    from regtool.preprocess import prepare_pair
    from regtool.verify import Verifier, score_poses

    cal = _write_verifier(tmp_path / "verifier.json", (0.0, 1.0))
    res = regtool.register(box_pair.query, box_pair.ref, method="auto", weights=coarse_weights, calibration=cal,
                           fallback_below=1.0, fallback="vfm_fpfh")
    names = res.info["selection_candidates"]
    assert names[-1] == "vfm_fpfh" and not any(n == "ppf" for n in names)
    q, r = prepare_pair(box_pair.query, box_pair.ref)
    own, _ = score_poses(q, r, res.transformation[None], Verifier.load(cal))
    assert own[0] == pytest.approx(max(res.info["selection_scores"]["verifier"]), abs=1e-9)
    with pytest.raises(regtool.InputError, match="fallback"):
        regtool.register(box_pair.query, box_pair.ref, method="auto", weights=coarse_weights, fallback=["icp"])


def test_auto_without_a_calibration_file_is_an_input_error(coarse_weights, box_pair, tmp_path):
    import json

    with pytest.raises(regtool.InputError, match="verifier"):
        regtool.register(box_pair.query, box_pair.ref, method="auto", weights=coarse_weights,
                         calibration=str(tmp_path / "none.json"))
    path = tmp_path / "uncalibrated.json"
    path.write_text(json.dumps({"scorer": {"kind": "hand"}}))
    with pytest.raises(regtool.InputError, match="calibration"):
        regtool.register(box_pair.query, box_pair.ref, method="auto", weights=coarse_weights, calibration=str(path))


def test_selection_keeps_the_learned_candidate_of_highest_score(coarse_weights, box_pair):
    """verify=K scores K distinct learned hypotheses and keeps the best; the total is the
    verifier's selection score, and the confidence is the
    verifier's calibrated probability of the pick; verify=1 returns the model's own best
    hypothesis (a coarse-only model, as shipped). Without candidate refinement (refine_top=0)."""
    own = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=None, verify=1,
                           refine_top=0)
    assert np.allclose(own.transformation, own.info["T_coarse"]) and "selected" not in own.info
    verified = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=None,
                                verify=16, refine_top=0)
    scores = {k: np.array(v) for k, v in verified.info["selection_scores"].items()}
    assert len(scores["total"]) == 16
    assert verified.info["selected"] == f"learned_{int(np.argmax(scores['total']))}"
    assert verified.info["learned_candidate"] == int(np.argmax(scores["total"]))
    assert np.array_equal(scores["total"], scores["verifier"])
    poses = np.array(verified.info["selection_poses"])
    assert poses.shape == (16, 4, 4) and np.allclose(poses[verified.info["learned_candidate"]], verified.transformation)
    assert all(((scores[k] >= 0) & (scores[k] <= 1)).all() for k in ("fitness", "coverage", "probability"))
    pick = int(np.argmax(scores["total"]))
    # the confidence of a pick weighs its rivals (regtool.verify.consensus) when the verifier has a consensus scorer
    from regtool.verify import TERM_NAMES, Verifier

    consensus = verified.info["consensus"]
    pick_terms = {k: v for k, v in verified.info["verification"].items() if k in TERM_NAMES}
    assert verified.confidence == pytest.approx(Verifier.load().probability_in_set(pick_terms, consensus))
    assert verified.info["verification"]["mode_mass"] == pytest.approx(consensus["mode_mass"])
    assert verified.info["verification"]["score"] == pytest.approx(scores["verifier"][pick])
    with pytest.raises(regtool.InputError, match="verify"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, verify=0)


def test_selection_scores_rank_the_true_pose_first(box_pair):
    """Candidates: two wrong poses, then the ground-truth one. The selection stage's fitness,
    coverage, verifier score and total all rank it first."""
    from regtool.geometry.se3 import invert_transform
    from regtool.pipeline import SelectionStage
    from regtool.preprocess import prepare_pair

    q, r = prepare_pair(box_pair.query, box_pair.ref)
    T_true = box_pair.T_ref_m2c @ invert_transform(box_pair.T_query_m2c)
    wrong = [make_transform(random_rotation(np.random.default_rng(k), 60, 50), T_true[:3, 3] + 0.02) for k in (1, 2)]
    scores = SelectionStage(q, r).score(np.stack(wrong + [T_true]))
    for name in ("fitness", "coverage", "verifier", "total"):
        assert int(np.argmax(scores[name])) == 2, name
    assert scores["fitness"][2] > 0.9 and scores["coverage"][2] > 0.5


def test_refine_best_refines_the_best_distinct_candidates_and_keeps_what_the_verifier_prefers(box_pair, monkeypatch):
    """Candidates: a 6 degree near miss, a pose 2 degrees from it (not distinct: skipped), a wrong
    pose. With top=2 the near miss and the wrong pose are refined; the near miss's refined pose
    replaces it (closer to the truth, scored higher), and no refined pose scored lower is kept."""
    from regtool.geometry.se3 import invert_transform, rotation_error_deg
    from regtool.pipeline import SelectionStage, selection
    from regtool.preprocess import prepare_pair

    q, r = prepare_pair(box_pair.query, box_pair.ref)
    T_true = box_pair.T_ref_m2c @ invert_transform(box_pair.T_query_m2c)
    rng = np.random.default_rng(3)
    centre = q.points.mean(0)

    def turned(T, degrees, shift=0.0):
        """T turned by ``degrees`` about the query centroid's image in the reference, then shifted."""
        R = random_rotation(rng, degrees, degrees) @ T[:3, :3]
        return make_transform(R, T[:3, :3] @ centre + T[:3, 3] - R @ centre + [shift, 0.0, 0.0])

    near = turned(T_true, 6.0, 0.003)
    beside = turned(near, 2.0)
    wrong = turned(T_true, 90.0, 0.02)
    stage = SelectionStage(q, r)
    Ts = np.stack([near, beside, wrong])
    scores = stage.score(Ts)
    scores["total"] = np.array([1.0, 0.9, 0.5])     # the order the test is about
    Ts_in, total_in = Ts.copy(), scores["total"].copy()
    new_Ts, new_scores, info = stage.refine_best(Ts, scores, 2)
    np.testing.assert_array_equal(Ts, Ts_in)
    np.testing.assert_array_equal(scores["total"], total_in)
    assert info["indices"] == [0, 2]
    np.testing.assert_array_equal(new_Ts[1], beside)
    assert info["kept"][0] and new_scores["verifier"][0] >= scores["verifier"][0]
    assert rotation_error_deg(new_Ts[0][:3, :3], T_true[:3, :3]) < 0.5 * rotation_error_deg(near[:3, :3], T_true[:3, :3])
    if not info["kept"][1]:
        np.testing.assert_array_equal(new_Ts[2], wrong)
        assert new_scores["total"][2] == total_in[2]
    # the stage keeps its refinements: a second call refines nothing again and returns the same
    calls, real = [], selection.refine_poses
    monkeypatch.setattr(selection, "refine_poses", lambda *a, **k: calls.append(1) or real(*a, **k))
    again_Ts, again_scores, again = stage.refine_best(Ts, scores, 2)
    assert calls == [] and again == info
    np.testing.assert_array_equal(again_Ts, new_Ts)
    assert all(np.array_equal(again_scores[k], new_scores[k]) for k in new_scores)
    # the candidates' coarse ICP runs CANDIDATE_REFINE_ITERATIONS per level, the pick's fine level
    # PICK_REFINE_ITERATIONS
    runs = []
    monkeypatch.setattr(selection, "refine_poses", lambda *a, **k: runs.append(k) or real(*a, **k))
    SelectionStage(q, r).refine_best(Ts, scores, 2)
    assert [(k["levels"], k["max_iterations"]) for k in runs] == [
        (selection.CANDIDATE_REFINE_LEVELS, selection.CANDIDATE_REFINE_ITERATIONS),
        (selection.PICK_REFINE_LEVELS, selection.PICK_REFINE_ITERATIONS)]


def test_refine_top_returns_the_refined_selection_pick(coarse_weights, box_pair):
    """The pick is the best candidate after refine_candidates (its pose is the selection's), and
    at most refine_top candidates were refined."""
    res = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=None,
                           refine_top=2)
    info = res.info["candidate_refine"]
    assert len(info["refined"]) <= 2 and len(info["kept"]) == len(info["refined"])
    pick = res.info["selection_candidates"].index(res.info["selected"])
    assert res.info["selection_scores"]["total"][pick] == max(res.info["selection_scores"]["total"])
    np.testing.assert_array_equal(res.transformation, np.asarray(res.info["selection_poses"][pick]))
    assert "refine_candidates" in res.timings
    # one candidate (verify=1, no pool): its checked point-to-plane refinement
    from regtool.preprocess import prepare_pair
    from regtool.refine import refine_pose

    single = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=None, verify=1)
    q, r = prepare_pair(box_pair.query, box_pair.ref)
    np.testing.assert_array_equal(single.transformation, refine_pose(q, r, single.info["T_coarse"], "point_to_plane")[0])
    assert single.info["candidate_refine"]["refined"] == ["learned_0"]
    with pytest.raises(regtool.InputError, match="refine_top"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, refine_top=-1)


def test_training_validation_poses_are_those_of_method_cvsi(coarse_weights, box_pair):
    """A coarse-only model's in-training validation pose is the one cvsi (pool=None) returns."""
    from regtool.models.model import load_checkpoint
    from regtool.train.config import apply_overrides, load_config
    from regtool.train.task import CvsiTask

    model = load_checkpoint(coarse_weights)
    task = CvsiTask(apply_overrides(load_config("tiny"), {"model.use_fine": False}))
    batch = task.pairs_to_batch([box_pair])
    T_val = task.predicted_poses(model, None, batch, [box_pair])[0]
    res = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool=None)
    assert np.allclose(T_val, res.transformation)


def test_cvsi_and_its_vfm_fpfh_pool_member_run_the_backbone_once_per_view(coarse_weights, box_pair, monkeypatch):
    """Both encode the same masked crop with the same backbone: its maps are kept on each view,
    and vfm_fpfh's pose is the one it finds on its own (the maps are the same numbers)."""
    from regtool.models.backbone import FrozenBackbone

    calls = []
    original = FrozenBackbone.stage_maps
    monkeypatch.setattr(FrozenBackbone, "stage_maps", lambda self, images: calls.append(len(images)) or original(self, images))
    res = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=coarse_weights, pool="vfm_fpfh",
                           stop_above=None, refine_top=0)   # vfm_fpfh's pose as it came, unrefined
    assert res.info["pool_run"] and calls == [1, 1]                  # the reference's crop, the query's
    calls.clear()
    alone = regtool.register(box_pair.query, box_pair.ref, method="vfm_fpfh")
    assert calls == [1, 1]
    pooled = res.info["selection_poses"][res.info["selection_candidates"].index("vfm_fpfh")]
    np.testing.assert_array_equal(np.asarray(pooled), alone.transformation)


def test_weights_by_name_resolve_to_the_shipped_files_and_bring_their_verifier():
    from regtool.backends.cvsi import resolve_weights
    from regtool.backends.named_weights import DEFAULT_WEIGHTS, NAMED_WEIGHTS, WEIGHTS_DIR

    assert resolve_weights(None) == DEFAULT_WEIGHTS
    for name, (checkpoint, verifier) in NAMED_WEIGHTS.items():
        assert resolve_weights(name) == WEIGHTS_DIR / checkpoint
        assert (WEIGHTS_DIR / verifier).is_file()
    with pytest.raises(regtool.InputError, match=r"unknown name 'nope'.*b0"):
        resolve_weights("nope")


def test_a_weights_name_brings_its_verifier_unless_the_caller_gives_one(box_pair):
    from regtool.api import _verification
    from regtool.backends.named_weights import NAMED_WEIGHTS, WEIGHTS_DIR
    from regtool.backends.registry import get_backend

    cvsi = get_backend("cvsi", {"weights": "b0"})
    assert _verification({}, [cvsi]).verifier == str(WEIGHTS_DIR / NAMED_WEIGHTS["b0"][1])
    assert _verification({"verifier": "mine.json"}, [cvsi]).verifier == "mine.json"
    assert _verification({}, [get_backend("cvsi", {})]).verifier is None       # the shipped one


def test_the_named_weights_are_the_models_they_claim():
    """b0 (the default): CVSI, RAGC and IVSP off, and the only named weights that ship."""
    from regtool.backends.named_weights import DEFAULT_WEIGHTS, NAMED_WEIGHTS, WEIGHTS_DIR
    from regtool.models.model import load_payload

    switches = {}
    for name, (checkpoint, _) in NAMED_WEIGHTS.items():
        config = load_payload(WEIGHTS_DIR / checkpoint, "weights")["config"]
        switches[name] = (config["use_cvsi"], config["use_ragc"], config["use_ivsp"])
    assert switches == {"b0": (False, False, False)}
    assert DEFAULT_WEIGHTS == WEIGHTS_DIR / NAMED_WEIGHTS["b0"][0]
    assert not list(WEIGHTS_DIR.glob("*full*")), "the withdrawn full model's files must not ship"


def test_weights_full_raises_an_input_error_that_says_why_and_how_to_get_the_model(box_pair):
    from regtool.backends.cvsi import resolve_weights

    with pytest.raises(regtool.InputError, match=r"'full'.*no longer ships.*real queries.*--export-weights"):
        resolve_weights("full")
    with pytest.raises(regtool.InputError, match=r"no longer ships.*full_B3_sep_l01_verifier\.json"):
        regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights="full", pool=None)


FULL_CHECKPOINT = ROOT / "training_checkpoints" / "full_B3_sep_l01_ckpt_last.pt"
FULL_VERIFIER = ROOT / "training_checkpoints" / "full_B3_sep_l01_verifier.json"


@pytest.mark.skipif(not FULL_CHECKPOINT.is_file(), reason="the repository's training_checkpoints/ is not here")
def test_the_full_model_exported_from_its_trainer_checkpoint_registers_with_its_own_verifier(tmp_path, box_pair):
    from regtool.api import _verification
    from regtool.backends.registry import get_backend
    from regtool.models.model import load_checkpoint
    from regtool.train.task import export_weights

    path = export_weights(FULL_CHECKPOINT, tmp_path / "full.pt")
    config = load_checkpoint(path).config
    assert (config.use_cvsi, config.cvsi_shared, config.use_ragc, config.use_ivsp) == (True, False, True, True)
    cvsi = get_backend("cvsi", {"weights": str(path)})
    assert _verification({}, [cvsi]).verifier is None                    # a path: the shipped one ...
    assert _verification({"verifier": str(FULL_VERIFIER)}, [cvsi]).verifier == str(FULL_VERIFIER)   # ... unless given
    res = regtool.register(box_pair.query, box_pair.ref, method="cvsi", weights=str(path),
                           verifier=str(FULL_VERIFIER), pool=None)
    assert res.method == "cvsi" and np.all(np.isfinite(res.transformation)) and 0.0 <= res.confidence <= 1.0
    assert "verification" in res.info
