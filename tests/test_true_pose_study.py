"""examples/true_pose_study.py: the true pose refined by ICP, on the rendered sample pairs."""
from pathlib import Path

import pytest

from tests._examples import load_example

DATA = Path(__file__).resolve().parents[1] / "data_samples"


@pytest.fixture(scope="module")
def study():
    return load_example("true_pose_study")


def test_the_refined_truth_stays_right_on_clean_view_pairs_and_is_reported_per_pair(study, capsys):
    rows = study.study(str(DATA), n_pairs=6, truth_only=True)
    assert len(rows) == 6 and all("returned_right" not in r for r in rows)
    view_pairs = [r for r in rows if r["pair"].startswith("view-pairs")]
    assert len(view_pairs) == 3
    # default sensor, ground-truth masks: the depth holds the true pose (a rate, with a margin)
    assert sum(r["refined_truth_right"] for r in view_pairs) >= 2
    assert all(r["refined_truth_right"] == (r["refined_truth_mssd_d"] < 0.1) for r in rows)
    assert all(0.0 <= r["true_probability"] <= 1.0 for r in rows)
    assert study.main(["--data", str(DATA), "--pairs", "2", "--truth-only"]) == 0
    assert "the refined truth stays right on" in capsys.readouterr().out
