"""examples/selection_study.py: picks by each rule among the candidates a pool allows, emulated
method poses, and ground-truth errors of candidates that agree with regtool.eval.metrics."""
from pathlib import Path

import numpy as np
import pytest

from tests._examples import load_example


def _study():
    return load_example("selection_study")


def _record(group, ar, fitness, agreement, names=("learned_0", "learned_1", "ppf")):
    zeros = np.zeros(len(names))
    return {"names": list(names), "group": group, "ar": np.array(ar, float), "fitness": np.array(fitness, float),
            "coverage": zeros, "agreement": np.array(agreement, float), "success": np.array(ar) > 0.5}


def _rows(text):
    return {line.split(" | ")[0].strip("| "): line for line in text.splitlines() if line.startswith("| ")}


def test_table_picks_by_rule_within_the_pool():
    study = _study()
    recs = [_record("mild", [0.2, 0.6, 1.0], [0.9, 0.5, 0.7], [0.0, 0.9, 0.1]),
            _record("mild", [0.0, 0.4, 0.8], [0.1, 0.2, 0.3], [0.0, 0.0, 0.0])]
    rules = {"current (cvsi)": lambda r: r["fitness"], "verifier": lambda r: r["agreement"]}
    rows = _rows(study.selection_table(recs, rules, ["ppf"]))
    assert rows["oracle"].endswith("| 90.0 |")                 # ppf is best in both pairs
    assert rows["current (cvsi)"].endswith("| 50.0 |")         # learned_0 (0.2), then ppf (0.8)
    assert "| 30.0 (-50%) |" in rows["verifier"]               # learned_1 (0.6); ties: the first (0.0)
    rows = _rows(study.selection_table(recs, rules, []))
    assert rows["oracle"].endswith("| 50.0 |")                 # without ppf: learned_1 in both


def test_method_poses_are_the_pool_backends_own_and_cvsi_picks_by_the_rule():
    study = _study()
    rec = _record("mild", [0.2, 0.6, 1.0, 0.0], [0.9, 0.5, 0.7, 0.95], [0, 0, 0, 0],
                  names=("learned_0", "learned_1", "vfm_fpfh", "ppf"))
    rule = lambda r: r["fitness"]  # noqa: E731
    assert study.method_pose_index(rec, "ppf", rule) == 3
    assert study.method_pose_index(rec, "cvsi_learned", rule) == 0
    assert study.method_pose_index(rec, "cvsi", rule) == 3                      # the default pool has ppf
    assert study.method_pose_index(rec, "fpfh_ransac", rule) is None


def test_candidate_errors_agree_with_the_metrics_module():
    from regtool.eval import metrics
    from regtool.geometry.se3 import invert_transform, make_transform

    study = _study()
    rng = np.random.default_rng(0)

    class Pair:
        model_points = rng.uniform(-0.05, 0.05, (300, 3))
        angles = np.deg2rad(np.arange(0, 360, 30))
        symmetries = np.stack([make_transform(np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0],
                                                        [0, 0, 1]]), [0, 0, 0]) for a in angles])
        T_query_m2c = make_transform(np.eye(3), [0.01, 0.0, 0.6])
        T_ref_m2c = make_transform(np.eye(3), [0.0, 0.02, 0.7])

        class query:
            K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])

    T_gt = Pair.T_ref_m2c @ invert_transform(Pair.T_query_m2c)
    Ts = np.stack([T_gt, make_transform(np.eye(3), [0.01, 0, 0]) @ T_gt,
                   T_gt @ make_transform(Pair.symmetries[3][:3, :3] @ Pair.symmetries[1][:3, :3].T, [0, 0.003, 0])])
    mssd, mspd = study.candidate_errors(Ts, Pair, n_coarse=50, n_refine=3)
    for T, a, b in zip(Ts, mssd, mspd):
        T_est = invert_transform(T) @ Pair.T_ref_m2c
        assert np.isclose(a, metrics.mssd(T_est, Pair.T_query_m2c, Pair.model_points, Pair.symmetries))
        assert np.isclose(b, metrics.mspd(T_est, Pair.T_query_m2c, Pair.model_points, Pair.query.K, Pair.symmetries))


def test_selection_misses_classifies_a_wrong_pick_beside_a_right_candidate():
    from types import SimpleNamespace

    from regtool.geometry.se3 import make_transform, random_rotation

    misses_mod = load_example("selection_misses")
    T_q = make_transform(np.eye(3), [0.0, 0.0, 0.8])
    T_r = make_transform(random_rotation(np.random.default_rng(0), 40.0, 40.0), [0.1, 0.0, 0.9])
    pair = SimpleNamespace(T_query_m2c=T_q, T_ref_m2c=T_r, symmetries=np.eye(4)[None])
    T_true = T_r @ np.linalg.inv(T_q)
    turn = make_transform(random_rotation(np.random.default_rng(1), 20.0, 20.0), [0.0, 0.0, 0.0])
    record = {"pair_id": "p", "names": ["learned_0", "ppf"], "poses": [T_true, T_true @ turn],
              "success": [True, False], "terms": {"a": np.array([0.2, 0.9]), "b": np.array([0.5, 0.1])}}
    verifier = SimpleNamespace(scorer=lambda terms: terms["a"])      # prefers the wrong candidate
    misses, with_right = misses_mod.classify_misses([record], {"p": pair}, verifier)
    assert with_right == 1 and len(misses) == 1
    miss = misses[0]
    assert miss["kind"] == "near miss" and miss["source"] == "ppf" and miss["favouring"] == ["a"]
    assert abs(miss["rotation_deg"] - 20.0) < 1e-6 and abs(miss["margin"] - 0.7) < 1e-9
    assert [misses_mod.miss_kind(d) for d in (5, 15, 90, 170)] == ["slid", "near miss", "wrong pose", "flip"]


def test_the_weights_decision_rule_is_non_inferiority_in_points():
    compare = load_example("decide_weights").compare
    rng = np.random.default_rng(0)
    a = rng.uniform(0.3, 0.9, 400)
    same = compare(a, a, -1.0, -3.0)                      # identical runs: diff 0, interval [0, 0]
    assert same["diff"] == 0 and same["lo"] == 0 and same["non_inferior"]
    worse = compare(a, np.clip(a - 0.05, 0, 1), -1.0, -3.0)   # 5 points lower on every pair
    assert abs(worse["diff"] + 5.0) < 0.2 and not worse["non_inferior"]
    noisy = compare(a, np.clip(a + rng.normal(0, 0.3, 400), 0, 1), -1.0, -3.0)
    assert noisy["lo"] < noisy["diff"] < noisy["hi"]
    assert noisy["non_inferior"] == (noisy["diff"] >= -1.0 and noisy["lo"] >= -3.0)


def test_training_curves_join_a_resumed_runs_logs_in_step_order(tmp_path):
    read_curve = load_example("plot_training_curves").read_curve
    first, second = tmp_path / "a.csv", tmp_path / "b.csv"
    first.write_text("step,ar\n500,0.5\n1000,0.6\n1500,0.55\n")
    second.write_text("step,ar\n1500,0.58\n2000,0.7\n2500,\n")   # the resumed run re-validates 1500
    assert read_curve([str(first), str(second)]) == ([500, 1000, 1500, 2000], [0.5, 0.6, 0.58, 0.7])


def test_the_confidence_flag_counts_precision_and_recall_by_hand():
    flag_precision_recall = load_example("plot_reliability").flag_precision_recall
    right = {"errors": {"mssd": 0.01}, "diameter": 1.0}
    wrong = {"errors": {"mssd": 0.5}, "diameter": 1.0}
    records = [dict(right, confidence=0.9), dict(wrong, confidence=0.8), dict(right, confidence=0.3),
               dict(wrong, confidence=0.1)]
    assert flag_precision_recall(records, 0.5) == (0.5, 0.5, 2)     # flags 0.9 (right) and 0.8 (wrong)
    precision, recall, n = flag_precision_recall(records, 0.95)
    assert np.isnan(precision) and recall == 0.0 and n == 0


def test_recalibrate_refits_the_consensus_scorer_on_returned_picks_and_maps_each_method(tmp_path):
    """Cached examples (no registration runs): on the training picks success follows q2r_normal
    and the current consensus score is noise, so the refitted scorer must read q2r_normal, rank
    the tuning picks better than the current score, and its map must be non-decreasing; ppf's
    scores get their own map."""
    import json

    from regtool.eval.recalls import auroc
    from regtool.verify import TERM_NAMES, Verifier

    recal = load_example("recalibrate")
    rng = np.random.default_rng(0)
    cache = tmp_path / "cache"
    cache.mkdir()

    def rows(n):
        normal = rng.random(n)
        ok = rng.random(n) < normal                     # P(right) = q2r_normal
        noise = {t: rng.random(n) for t in TERM_NAMES}     # every other term: noise
        return [{"pair_id": f"p{k}", "score": float(rng.normal()), "success": bool(s),
                 "verification": {**{t: float(noise[t][k]) for t in TERM_NAMES}, "q2r_normal": float(v),
                                  "confidence_score": float(rng.normal()), "mode_mass": 0.5, "margin": 1.0,
                                  "sources": 0.5}}
                for k, (v, s) in enumerate(zip(normal, ok))]

    for folder, n in (("train", 300), ("tune", 200)):
        for run in ("cvsi_pooled", "cvsi_learned"):
            (cache / f"{folder}__{run}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows(n)))
    ppf = [{"pair_id": f"p{k}", "score": float(k), "success": k >= 100} for k in range(200)]
    (cache / "tune__ppf.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ppf))
    start = {"selection": {"kind": "hand"}, "confidence": {"kind": "hand"},
             "consensus": {"scorer": {"kind": "linear", "features": ["mode_mass"], "mean": [0.0], "std": [1.0],
                                      "weights": [1.0], "bias": 0.0},
                           "calibration": {"x": [0.0, 1.0], "y": [0.0, 1.0]}}}
    (tmp_path / "start.json").write_text(json.dumps(start))
    out = tmp_path / "verifier.json"
    assert recal.main(["--data", "tune", "--fit-consensus-on", "train", "--cache", str(cache), "--methods", "cvsi",
                       "ppf", "--verifier", str(tmp_path / "start.json"), "--out", str(out)]) == 0
    verifier = Verifier.load(out)
    scorer = verifier.consensus_scorer
    assert "q2r_normal" in scorer.features
    assert scorer.weights[scorer.features.index("q2r_normal")] > 0
    tune = [json.loads(line) for run in ("cvsi_pooled", "cvsi_learned")
            for line in (cache / f"tune__{run}.jsonl").read_text().splitlines()]
    new = [verifier.consensus_score(recal.row_terms(r), r["verification"]) for r in tune]
    ok = [r["success"] for r in tune]
    assert auroc(new, ok) > auroc([r["score"] for r in tune], ok) + 0.1
    assert np.all(np.diff(verifier.consensus_calibration.y) >= 0)
    assert verifier.probability([50.0], "ppf")[0] < 0.1 and verifier.probability([150.0], "ppf")[0] > 0.9


def _kept_verifier(selection: dict) -> dict:
    """A small verifier JSON for the refit tests: ``selection``, a confidence of fitness, a
    consensus of mode_mass, both mapped by one straight line."""
    line = {"x": [-5.0, 5.0], "y": [0.0, 1.0]}
    return {"selection": selection,
            "confidence": {"kind": "linear", "features": ["fitness"], "mean": [0.5], "std": [0.3], "weights": [1.0],
                           "bias": 0.0},
            "calibration": line,
            "consensus": {"scorer": {"kind": "linear", "features": ["mode_mass"], "mean": [0.0], "std": [1.0],
                                     "weights": [1.0], "bias": 0.0}, "calibration": line}}


def test_refit_confidence_learns_the_visible_overlap_and_keeps_the_early_stop(tmp_path):
    """Synthetic candidate records (no registration runs): the pick is the candidate of highest
    fitness, and it is right with probability q2r_facing (every other term is noise), so the
    refitted consensus scorer must read q2r_facing with a positive weight and rank the tuning
    returns better than the kept verifier; the kept selection and, as the early stop, the kept
    confidence, calibration and consensus are written unchanged."""
    import json

    from regtool.eval.recalls import auroc
    from regtool.verify import TERM_NAMES, Verifier

    refit = load_example("refit_confidence")
    rng = np.random.default_rng(0)
    cache = tmp_path / "cache"
    cache.mkdir()
    names = ["learned_0", "learned_1", "vfm_fpfh", "ppf"]
    points = rng.normal(size=(50, 3))

    def records(n, tag):
        out = []
        for k in range(n):
            terms = {t: rng.random(len(names)).tolist() for t in TERM_NAMES}
            poses = [np.eye(4) for _ in names]
            for i, T in enumerate(poses):       # distinct poses: every candidate a rival
                T[:3, 3] = [0.5 * i, 0.0, 0.0]
            best = int(np.argmax(terms["fitness"]))
            mssd = [0.5] * len(names)
            mssd[best] = 0.01 if rng.random() < terms["q2r_facing"][best] else 0.5
            out.append({"pair_id": f"{tag}{k}", "group": "real-reference", "diameter": 1.0, "names": names,
                        "poses": [T.tolist() for T in poses], "ar": [1.0 - m for m in mssd], "mssd": mssd,
                        "fitness": terms["fitness"], "coverage": terms["coverage"], "terms": terms,
                        "query_points": points.tolist(), "ref_extent": 1.0})
        return out

    for name, n in (("train", 400), ("tune", 200)):
        (cache / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records(n, name)))
    kept = _kept_verifier({"kind": "linear", "features": ["fitness"], "mean": [0.0], "std": [1.0], "weights": [1.0],
                           "bias": 0.0})
    (tmp_path / "kept.json").write_text(json.dumps(kept))
    out = tmp_path / "verifier.json"
    assert refit.main(["--cache", str(cache), "--train", "train", "--tune", "tune", "--verifier",
                       str(tmp_path / "kept.json"), "--l2", "1", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["selection"] == kept["selection"] and written["confidence"] == kept["confidence"]
    assert written["early_stop"] == {k: kept[k] for k in ("confidence", "calibration", "consensus")}
    verifier, old = Verifier.load(out), Verifier.load(tmp_path / "kept.json")
    scorer = verifier.consensus_scorer
    assert scorer.weights[scorer.features.index("q2r_facing")] > 0
    tune = [r for r in _study().load_cache(cache / "tune.jsonl")]
    picks = [refit.returned_pick(r, old, refit.stop_above()) for r in tune]
    ok = [bool(r["success"][i]) for r, (i, _) in zip(tune, picks)]
    terms = [{k: v[i:i + 1] for k, v in r["terms"].items()} for r, (i, _) in zip(tune, picks)]
    new = [verifier.probability_in_set(t, c) for t, (_, c) in zip(terms, picks)]
    before = [old.probability_in_set(t, c) for t, (_, c) in zip(terms, picks)]
    assert auroc(new, ok) > auroc(before, ok) + 0.1
    assert all(verifier.stop_probability(t, c) == pytest.approx(b) for t, (_, c), b in zip(terms, picks, before))


def test_refit_confidence_on_returned_poses_learns_what_makes_them_right(tmp_path):
    """Synthetic collect_returns.py records (no registration runs): each pair's returned pose is
    right with probability q2r_colour (every other term is noise), so the consensus scorer refitted
    with --returns must read q2r_colour with a positive weight and rank the tuning returns better
    than the kept verifier, whose early stop it keeps."""
    import json

    from regtool.eval.recalls import auroc
    from regtool.verify import TERM_NAMES, Verifier

    refit = load_example("refit_confidence")
    rng = np.random.default_rng(1)

    def records(n, name):
        out = []
        for k in range(n):
            terms = {t: float(rng.random()) for t in TERM_NAMES}
            terms.update(mode_mass=float(rng.random()), margin=float(rng.normal()), sources=0.5)
            right = rng.random() < terms["q2r_colour"]
            out.append({"set": name, "pair_id": f"{name}{k}", "group": "real-reference",
                        "rotation_deg": float(rng.uniform(0, 180)), "mssd_d": 0.02 if right else 0.4,
                        "confidence": 0.5, "selected": "learned_0", "seed": 0, "terms": terms})
        return out

    returns = tmp_path / "returns.jsonl"
    returns.write_text("".join(json.dumps(r) + "\n" for name, n in (("train", 400), ("tune", 200))
                               for r in records(n, name)))
    kept = _kept_verifier({"kind": "hand"})
    (tmp_path / "kept.json").write_text(json.dumps(kept))
    out = tmp_path / "verifier.json"
    assert refit.main(["--returns", str(returns), "--train", "train", "--tune", "tune", "--verifier",
                       str(tmp_path / "kept.json"), "--features", "pick", "--l2", "1", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["consensus_refit"]["rows"] == "returned"
    assert written["early_stop"] == {k: kept[k] for k in ("confidence", "calibration", "consensus")}
    verifier, old = Verifier.load(out), Verifier.load(tmp_path / "kept.json")
    scorer = verifier.consensus_scorer
    assert scorer.weights[scorer.features.index("q2r_colour")] > 0
    tune = [r for r in map(json.loads, returns.read_text().splitlines()) if r["set"] == "tune"]
    ok = [r["mssd_d"] < 0.1 for r in tune]
    new = [verifier.probability_in_set(r["terms"], r["terms"]) for r in tune]
    before = [old.probability_in_set(r["terms"], r["terms"]) for r in tune]
    assert auroc(new, ok) > auroc(before, ok) + 0.1


def test_collect_returns_records_the_default_pose_and_every_term(tmp_path):
    """examples/collect_returns.py on one rendered pair of data_samples: the record's error is the
    default's own pose's (registered again here), its terms include the extended ones the
    recording verifier asks for, and its confidence is the shipped one's (that the shipped
    verifier's poses are its early_stop block's: tests/test_verify.py)."""
    import json

    import regtool
    from regtool.data.pairs import load_pairs
    from regtool.eval.metrics import mssd

    data = Path(__file__).resolve().parents[1] / "data_samples"
    out = tmp_path / "returns.jsonl"
    collect = load_example("collect_returns")
    pair = load_pairs(data)[0]
    assert collect.main(["--out", str(out), "--data", str(data)]) == 0
    record = json.loads(out.read_text().splitlines()[0])
    res = regtool.register(pair.query, pair.ref)
    error = mssd(res.transformation @ pair.T_query_m2c, pair.T_ref_m2c, pair.model_points, pair.symmetries)
    assert record["pair_id"] == pair.pair_id and record["mssd_d"] == pytest.approx(error / pair.diameter)
    assert record["confidence"] == pytest.approx(res.confidence)
    assert {"q2r_facing", "r2q_normal", "mode_mass"} <= set(record["terms"])
