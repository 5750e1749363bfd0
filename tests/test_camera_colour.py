"""Camera colour augmentation (regtool.data.camera_colour) and its training switch."""
import numpy as np

from regtool.data.camera_colour import CameraColour, apply_camera_colour
from regtool.train.config import load_config


def _image(seed=0):
    return np.random.default_rng(seed).integers(0, 256, (16, 20, 3), dtype=np.uint8)


def test_a_failed_draw_leaves_the_image_alone():
    rgb = _image()
    assert apply_camera_colour(rgb, np.random.default_rng(1), CameraColour(prob=0.0)) is rgb


def test_exposure_alone_scales_and_clips_by_hand():
    cfg = CameraColour(prob=1.0, exposure=(2.0, 2.0), white_balance_std=0.0, saturation=(1.0, 1.0),
                       gamma=(1.0, 1.0))
    rgb = np.array([[[10, 100, 200]]], np.uint8)
    assert apply_camera_colour(rgb, np.random.default_rng(0), cfg).tolist() == [[[20, 200, 255]]]


def test_zero_saturation_gives_each_pixels_grey_level_and_gamma_bends_it():
    rgb = np.array([[[30, 90, 120]]], np.uint8)                     # grey level 80
    flat = CameraColour(prob=1.0, exposure=(1.0, 1.0), white_balance_std=0.0, saturation=(0.0, 0.0),
                        gamma=(1.0, 1.0))
    assert apply_camera_colour(rgb, np.random.default_rng(0), flat).tolist() == [[[80, 80, 80]]]
    bent = CameraColour(prob=1.0, exposure=(1.0, 1.0), white_balance_std=0.0, saturation=(0.0, 0.0),
                        gamma=(0.5, 0.5))
    expected = round(255 * (80 / 255) ** 0.5)                        # 143
    assert apply_camera_colour(rgb, np.random.default_rng(0), bent).tolist() == [[[expected] * 3]]


def test_default_draws_brighten_on_average_and_spread_the_views():
    rgb = np.full((8, 8, 3), 80, np.uint8)
    rng = np.random.default_rng(3)
    levels = np.array([apply_camera_colour(rgb, rng).mean() for _ in range(200)])
    assert 95 < np.median(levels) < 130                             # renders are darker than real frames
    assert np.percentile(levels, 90) - np.percentile(levels, 10) > 50
    assert (levels == 80).mean() > 0.1                              # prob 0.8: some views stay as rendered


def test_training_source_recolours_each_view_reproducibly_and_leaves_shared_pairs_alone(monkeypatch):
    from regtool.train import data_source

    cfg = load_config("tiny", ["data.source=view-cache", "data.n_train_objects=2", "data.camera_colour=true"]).data
    plain = data_source.training_pair_source(load_config("tiny", ["data.source=view-cache",
                                                                  "data.n_train_objects=2"]).data)[0](5, 0)
    a = data_source.training_pair_source(cfg)[0](5, 0)
    b = data_source.training_pair_source(cfg)[0](5, 0)
    assert (a.query.rgb == b.query.rgb).all() and (a.ref.rgb == b.ref.rgb).all()
    assert (a.query.depth == plain.query.depth).all()                # colour only
    assert not ((a.query.rgb == plain.query.rgb).all() and (a.ref.rgb == plain.ref.rgb).all())

    shared = plain                                                   # a rendered set hands out one object
    monkeypatch.setattr(data_source, "_pair_source", lambda c: ((lambda position, attempt: shared), True, 1))
    before_q, before_r = shared.query.rgb.copy(), shared.ref.rgb.copy()
    draw = data_source.training_pair_source(cfg)[0]
    draw(0, 0), draw(1, 0)
    assert (shared.query.rgb == before_q).all() and (shared.ref.rgb == before_r).all()
