"""examples/tracking_study.py: the starts it makes and one run of the study on the sample pairs."""
from pathlib import Path

import numpy as np
import pytest

from regtool.geometry.se3 import invert_transform, rotation_angle_deg
from tests._examples import load_example

DATA = Path(__file__).resolve().parents[1] / "data_samples"


@pytest.fixture(scope="module")
def study():
    return load_example("tracking_study")


def test_a_start_is_the_truth_turned_by_the_angle_about_the_centre_and_shifted_by_the_distance(study):
    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.7]
    centre = np.array([0.05, 0.0, 0.6])
    for deg, shift in ((2.0, 0.0), (20.0, 0.004)):
        start = study.perturbed(T, centre, deg, shift, rng)
        delta = start @ invert_transform(T)          # what was done to the truth, in the reference frame
        assert rotation_angle_deg(delta[:3, :3]) == pytest.approx(deg, abs=1e-9)
        moved_centre = delta[:3, :3] @ centre + delta[:3, 3]
        assert np.linalg.norm(moved_centre - centre) == pytest.approx(shift, abs=1e-12)


def test_the_study_runs_every_row_on_the_sample_pairs(study, capsys, tmp_path):
    out = tmp_path / "table.json"
    assert study.main(["--data", str(DATA), "--pairs", "2", "--deg", "5", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    for row in ("| cvsi |", "| icp track | 5 |", "| open3d_reference_icp |", "| track, cvsi below 0.05 | 5 |"):
        assert row in printed
    import json

    rows = json.loads(out.read_text())
    assert all(0.0 <= r["ar"] <= 100.0 and r["median_s"] > 0 for r in rows)
