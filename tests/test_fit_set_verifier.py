"""examples/fit_set_verifier.py fit: on synthetic candidates whose success follows one feature, the
fit weighs that feature, its probability rises with it, and the pick stays the noisy-or's unless
the score's picks are better on the fitting pairs."""
import json

import numpy as np

from regtool.verify.set_scoring import SET_FEATURES
from tests._examples import load_example


def _rows(rng, n_pairs, noisy_or_picks_right: bool):
    rows = []
    for i in range(n_pairs):
        X = rng.normal(size=(6, len(SET_FEATURES)))
        right = X[:, 0] > 0.8                                         # success follows "max"
        best = int(np.argmax(X[:, 0]))
        pick = best if noisy_or_picks_right else int(np.argmin(X[:, 0]))
        rows.append({"pair_id": f"ref-set-2_9_{i:06d}", "features": X.tolist(), "right": right.tolist(),
                     "ar": right.astype(float).tolist(), "pick": pick})
    return rows


def test_fit_weighs_the_feature_success_follows_and_keeps_the_better_pick(tmp_path):
    rng = np.random.default_rng(0)
    study = load_example("fit_set_verifier")
    for noisy_or_good, expect_picks in ((True, False), (False, True)):
        data = tmp_path / f"rows_{noisy_or_good}.jsonl"
        data.write_text("\n".join(json.dumps(r) for r in _rows(rng, 150, noisy_or_good)))
        summary = study.fit(str(data), str(tmp_path / "v.json"))
        weights = summary["weights"]
        assert weights["max"] > 3 * max(abs(v) for k, v in weights.items() if k != "max")
        assert summary["picks"] is expect_picks
        v = json.loads((tmp_path / "v.json").read_text())
        assert np.all(np.diff(v["calibration"]["y"]) >= 0) and v["fitted_on"].startswith("150 pairs: ref-set-2_9")
