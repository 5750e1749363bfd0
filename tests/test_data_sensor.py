"""Sensor effects: each one switchable, with the documented magnitude and place."""
import numpy as np
import pytest

from regtool.data.sensor import (SensorConfig, apply_depth_effects, apply_rgb_effects, axial_sigma_m,
                                 to_sensor_depth)

OFF = SensorConfig.clean()


def _only(**on):
    return SensorConfig(**{**OFF.__dict__, **on})


def _step_depth():
    d = np.full((120, 160), 1.0, np.float32)
    d[:, 80:] = 0.6  # a depth edge at column 80
    return d


def test_clean_config_changes_nothing():
    d = _step_depth()
    rgb = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    np.testing.assert_array_equal(apply_depth_effects(d, np.random.default_rng(0), OFF), d)
    np.testing.assert_array_equal(apply_rgb_effects(rgb, np.random.default_rng(0), OFF), rgb)
    raw, scale = to_sensor_depth(d, OFF)
    assert raw.dtype == np.float32 and scale == 1.0


def test_axial_noise_has_kinect_sigma_at_its_depth():
    d = np.full((200, 200), 1.0, np.float32)
    out = apply_depth_effects(d, np.random.default_rng(1), _only(axial_noise=True, noise_scale=(1.0, 1.0)))
    assert np.std(out - d) == pytest.approx(axial_sigma_m(1.0), rel=0.05)
    assert axial_sigma_m(1.0) == pytest.approx(0.0012 + 0.0019 * 0.36)


def test_flying_pixels_and_dropout_happen_only_at_depth_edges():
    d = _step_depth()
    out = apply_depth_effects(d, np.random.default_rng(2), _only(flying_pixels=True, edge_dropout=True))
    changed = np.argwhere(out != d)
    assert len(changed) > 10
    assert np.all(np.abs(changed[:, 1] - 79.5) <= 1.5)  # the two columns beside the edge
    flying = out[(out != d) & (out > 0)]
    assert np.all((flying >= 0.6) & (flying <= 1.0))  # between foreground and background


def test_quantisation_gives_uint16_millimetres():
    raw, scale = to_sensor_depth(np.array([[0.5004, 1.2346]], np.float32), SensorConfig())
    assert raw.dtype == np.uint16 and scale == 0.001
    np.testing.assert_array_equal(raw, [[500, 1235]])


def test_holes_remove_depth_and_rgb_effects_keep_uint8():
    d = np.full((120, 160), 1.0, np.float32)
    out = apply_depth_effects(d, np.random.default_rng(3), _only(holes=True, max_holes=3, dropout_prob=0.01))
    assert 0 < (out == 0).sum() < d.size * 0.3
    rgb = np.full((20, 20, 3), 100, np.uint8)
    noisy = apply_rgb_effects(rgb, np.random.default_rng(0), _only(rgb_noise=True, rgb_noise_sigma=(5.0, 5.0)))
    assert noisy.dtype == np.uint8 and 3 < noisy.astype(float).std() < 7
    bright = apply_rgb_effects(rgb, np.random.default_rng(0), _only(exposure=True, exposure_gain=(1.2, 1.2)))
    assert np.all(bright == 120)
