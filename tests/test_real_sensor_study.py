"""examples/real_sensor_study.py: the residual measures on hand-made depth images, and the study
running on the shared real frames."""
import numpy as np
import pytest

from tests._examples import load_example


@pytest.fixture(scope="module")
def study():
    return load_example("real_sensor_study")


def _plane_with_box(shape=(60, 80)):
    """A render: a plane sloping from 1.0 to 1.2 m across a 30 x 40 px box, 0 elsewhere; its silhouette."""
    render = np.zeros(shape)
    v, u = np.mgrid[15:45, 20:60]
    render[15:45, 20:60] = 1.0 + 0.004 * (u - 20) + 0.001 * (v - 15)
    return render, render > 0


def test_depth_equal_to_the_render_has_no_missing_pixels_no_noise_and_no_shift(study):
    render, sil = _plane_with_box()
    stats = study.residual_stats(render.copy(), render, sil)
    assert stats["missing_interior"] == 0 and stats["missing_at_1px"] == 0
    assert stats["sigma_mm"] == 0 and stats["bias_mm"] == 0 and stats["shift_px"] == 0


def test_a_shifted_depth_with_a_missing_rim_is_measured_as_such(study):
    render, sil = _plane_with_box()
    depth = np.roll(np.where(sil, render, 0.0), 2, axis=1)   # moved 2 px right
    depth[15:45, 22] = 0                                  # its first column has no depth
    stats = study.residual_stats(depth, render, sil)
    assert stats["bias_mm"] == pytest.approx(-8.0)   # moved right, the 4 mm/px slope reads 8 mm nearer
    assert stats["shift_px"] == 2
    assert stats["missing_at_1px"] > 0.2 and stats["missing_interior"] < 0.05


def test_the_study_runs_on_a_real_frame_and_the_simulated_depth_differs_from_the_real(study):
    from tests._real_data import real_data
    from regtool.data.sensor import SensorConfig

    rows = study.study([str(real_data('ycbv_000001'))], SensorConfig.real_like(), sim_seeds=2)
    assert [r["object"] for r in rows] == ["009_gelatin_box"]
    real, sim = rows[0]["real"], rows[0]["simulated"]
    assert 0 <= real["missing_interior"] < 0.1 and 0.5 < real["sigma_mm"] < 5.0   # mm-level, as the README says
    assert sim["sigma_mm"] > 0 and set(real) == set(sim)
