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


# ----------------------------------------------------------------- real-like effects (issue 16)
from regtool.data.sensor import projector_shadow, quantize_disparity, shift_image  # noqa: E402


def test_projector_shadow_lies_on_the_background_side_of_an_occluding_edge_along_plus_u():
    d = np.full((20, 40), 1.0, np.float32)
    d[:, :20] = 0.6                       # near surface on the left, background on the right
    shadow = projector_shadow(d, 3, 0.01)
    assert set(np.nonzero(shadow.any(axis=0))[0]) == {20, 21, 22}
    d_flipped = d[:, ::-1].copy()         # near surface on the right: the projector sees all
    assert not projector_shadow(d_flipped, 3, 0.01).any()


def test_disparity_quantisation_steps_grow_with_depth_squared():
    z = np.linspace(0.5, 2.0, 20000).astype(np.float64)
    q = quantize_disparity(z, 43.5, 0.125)
    step_1m = len(np.unique(q[(z > 0.95) & (z < 1.05)]))
    step_2m = len(np.unique(q[(z > 1.9) & (z < 2.0)]))
    # levels per 0.1 m: 0.1 / (z^2 0.125 / 43.5) = 34.8 at 1 m, 8.7 at 2 m (about)
    assert abs(step_1m - 34.8) <= 2 and abs(step_2m - 0.1 / (1.95 ** 2 * 0.125 / 43.5)) <= 2
    assert np.abs(q - z).max() <= 0.5 * 2.0 ** 2 * 0.125 / 43.5 * 1.01


def test_shift_image_moves_content_by_du_dv():
    img = np.zeros((10, 10), np.float32)
    img[4, 5] = 1.0
    out = shift_image(img, 2, -1)
    assert out[3, 7] == 1.0 and out.sum() == 1.0


def test_real_like_depth_loses_dark_texture_and_is_misregistered():
    d = np.full((120, 160), 0.8, np.float32)
    d[40:80, 60:100] = 0.6
    rgb = np.full((120, 160, 3), 128, np.uint8)
    rgb[:, :30] = 5                      # a dark stripe
    cfg = SensorConfig.real_like()
    cfg.texture_hole_prob = 1.0
    out = apply_depth_effects(d, np.random.default_rng(0), cfg, rgb=rgb)
    assert (out[:, 3:27] == 0).mean() > 0.8         # dark texture: no depth
    assert (out[:, 40:160] > 0).mean() > 0.8          # mid-grey texture: depth
    # the near square moved by 1-2 px: the valid-depth region of the square is not where it was
    near = (out > 0) & (out < 0.7)
    rows, cols = np.nonzero(near)
    assert abs(rows.mean() - 59.5) + abs(cols.mean() - 79.5) >= 0.7


def test_correlated_axial_noise_keeps_the_kinect_sigma():
    d = np.full((300, 300), 1.0, np.float32)
    cfg = _only(axial_noise=True, noise_scale=(1.0, 1.0), noise_correlation_px=1.5)
    out = apply_depth_effects(d, np.random.default_rng(1), cfg)
    assert np.std(out - d) == pytest.approx(axial_sigma_m(1.0), rel=0.15)
    # neighbours correlate (white noise would not)
    r = out - d
    assert np.corrcoef(r[:, :-1].ravel(), r[:, 1:].ravel())[0, 1] > 0.5


def test_default_sensor_config_has_no_real_like_effect():
    cfg = SensorConfig()
    assert not (cfg.shadows or cfg.texture_holes or cfg.disparity_quantization)
    assert cfg.misregistration_px == (0, 0) and cfg.noise_correlation_px == 0 and cfg.edge_band_px == 1
