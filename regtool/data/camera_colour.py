"""Camera colour augmentation: what a real camera does to colour that a render does not.

The renderer's images are darker, less saturated and lower in contrast than real frames of the
same objects (inside the object masks of data_samples/real: median grey level 109 against 79 in
the training view caches, 10th-90th percentiles 39-191 against 33-150, median HSV saturation 221
against 146), and two real captures of one object differ from each other by auto exposure and
white balance (the mustard bottle's median grey level 91 in one YCB-Video scene, 146 in another).
``SensorConfig``'s exposure and channel gains (0.7-1.3, 0.9-1.1) cover neither. This draws, per
view and independently, an exposure gain (log-uniform), per-channel white-balance gains, a
saturation scale and a gamma, and clips highlights as a camera does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CameraColour:
    """Ranges of the camera colour draw (each applied with probability ``prob`` per view).

    exposure: (low, high) multiplicative gain, drawn log-uniformly; white_balance_std: std of the
    log of each channel's gain; saturation: (low, high) scale of the chroma about the pixel's
    grey level; gamma: (low, high) exponent on [0, 1] intensities (< 1 brightens mid-tones).
    """
    prob: float = 0.8
    exposure: tuple[float, float] = (0.8, 2.6)
    white_balance_std: float = 0.08
    saturation: tuple[float, float] = (0.8, 1.8)
    gamma: tuple[float, float] = (0.7, 1.25)


def apply_camera_colour(rgb: np.ndarray, rng: np.random.Generator, cfg: CameraColour | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) uint8 RGB under one camera colour draw from ``rng``
    (unchanged, and nothing further drawn, when the draw against ``cfg.prob`` fails)."""
    cfg = cfg or CameraColour()
    if rng.uniform() >= cfg.prob:
        return rgb
    exposure = np.exp(rng.uniform(np.log(cfg.exposure[0]), np.log(cfg.exposure[1])))
    gains = (exposure * np.exp(rng.normal(0.0, cfg.white_balance_std, 3))).astype(np.float32)
    saturation = np.float32(rng.uniform(*cfg.saturation))
    gamma = np.float32(rng.uniform(*cfg.gamma))
    img = rgb.astype(np.float32) * (gains / np.float32(255.0))
    grey = img.mean(axis=2, keepdims=True)
    img -= grey
    img *= saturation
    img += grey
    np.clip(img, 0.0, 1.0, out=img)
    np.power(img, gamma, out=img)
    img *= np.float32(255.0)
    img += np.float32(0.5)
    return img.astype(np.uint8)
