"""Switchable sensor effects on noise-free renders.

Depth (metres, 0 = missing): Kinect-like axial noise sigma(z) = a + b (z - 0.4)^2 (Nguyen et al.
2012: a = 1.2 mm, b = 1.9 mm/m^2), missing depth and flying pixels at depth edges, random holes and
dropout, uint16 millimetre quantisation. RGB (uint8): Gaussian noise, blur, exposure, colour jitter.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class SensorConfig:
    axial_noise: bool = True
    noise_scale: tuple[float, float] = (0.5, 1.5)   # multiplies sigma(z)
    edge_dropout: bool = True
    edge_dropout_prob: float = 0.5
    flying_pixels: bool = True
    flying_prob: float = 0.3
    holes: bool = True
    max_holes: int = 3
    dropout_prob: float = 0.002
    quantize_mm: bool = True
    rgb_noise: bool = True
    rgb_noise_sigma: tuple[float, float] = (0.0, 6.0)   # in 0-255 units
    blur: bool = True
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    exposure: bool = True
    exposure_gain: tuple[float, float] = (0.7, 1.3)
    color_jitter: bool = True
    channel_gain: tuple[float, float] = (0.9, 1.1)

    @classmethod
    def clean(cls) -> "SensorConfig":
        """Every effect off (and no quantisation): the renderer's exact depth and colour."""
        return cls(axial_noise=False, edge_dropout=False, flying_pixels=False, holes=False,
                   quantize_mm=False, rgb_noise=False, blur=False, exposure=False, color_jitter=False)


_NOISE_BANK: np.ndarray | None = None


def standard_noise(rng: np.random.Generator, shape) -> np.ndarray:
    """float32 N(0, 1) noise of ``shape``: a random window of a fixed bank of normals (fast;
    only the window offset is drawn from ``rng``, so results stay deterministic)."""
    global _NOISE_BANK
    n = int(np.prod(shape))
    if _NOISE_BANK is None or len(_NOISE_BANK) < 2 * n:
        size = max(1 << 21, 2 * n)
        _NOISE_BANK = np.random.default_rng(12345).standard_normal(size, dtype=np.float32)
    start = int(rng.integers(0, len(_NOISE_BANK) - n + 1))
    return _NOISE_BANK[start:start + n].reshape(shape)


def axial_sigma_m(z: np.ndarray) -> np.ndarray:
    """Kinect axial noise standard deviation (metres) at depth z (metres)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def depth_edges(depth_m: np.ndarray, rel_threshold: float = 0.03) -> np.ndarray:
    """(H, W) bool: pixels whose 3x3 neighbourhood spans a depth jump > rel_threshold x depth."""
    big = np.where(depth_m > 0, depth_m, 0).astype(np.float32)
    hi = cv2.dilate(big, np.ones((3, 3), np.uint8))
    lo = cv2.erode(np.where(depth_m > 0, depth_m, 1e4).astype(np.float32), np.ones((3, 3), np.uint8))
    return (depth_m > 0) & ((hi - lo) > rel_threshold * np.maximum(depth_m, 1e-3)) & (lo < 1e3)


def apply_depth_effects(depth_m: np.ndarray, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """(H, W) float metres -> (H, W) float32 metres with the enabled effects (0 = missing)."""
    d = np.array(depth_m, np.float32, copy=True)
    flat = d.reshape(-1)
    if cfg.flying_pixels or cfg.edge_dropout:
        edge_idx = np.flatnonzero(depth_edges(d))  # sparse: draw random numbers for these only
        u = rng.uniform(size=len(edge_idx))
        if cfg.flying_pixels:
            valid = d > 0
            hi = cv2.dilate(d, np.ones((3, 3), np.uint8)).reshape(-1)
            lo = cv2.erode(np.where(valid, d, 1e4).astype(np.float32), np.ones((3, 3), np.uint8)).reshape(-1)
            fly = edge_idx[u < cfg.flying_prob]
            alpha = rng.uniform(size=len(fly)).astype(np.float32)
            flat[fly] = lo[fly] + alpha * (hi[fly] - lo[fly])
        if cfg.edge_dropout:
            start = cfg.flying_prob if cfg.flying_pixels else 0.0
            drop = (u >= start) & (u < start + (1 - start) * cfg.edge_dropout_prob)
            flat[edge_idx[drop]] = 0
    if cfg.axial_noise:
        scale = rng.uniform(*cfg.noise_scale)
        noise = standard_noise(rng, d.shape)
        d = (d + scale * axial_sigma_m(d) * noise) * (d > 0)
        flat = d.reshape(-1)
    if cfg.holes:
        h, w = d.shape
        holes = np.zeros(d.shape, np.uint8)
        for _ in range(int(rng.integers(0, cfg.max_holes + 1))):
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            ax = (int(rng.integers(2, max(3, w // 40))), int(rng.integers(2, max(3, h // 40))))
            cv2.ellipse(holes, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        np.copyto(d, np.float32(0), where=holes > 0)
        n_drop = int(rng.binomial(d.size, cfg.dropout_prob))
        flat[rng.integers(0, d.size, n_drop)] = 0
    np.maximum(d, 0, out=d)
    return d.astype(np.float32, copy=False)


def to_sensor_depth(depth_m: np.ndarray, cfg: SensorConfig) -> tuple[np.ndarray, float]:
    """Metres -> (raw depth, depth_scale metres per unit): uint16 mm (0.001) or float32 metres (1.0)."""
    if cfg.quantize_mm:
        return np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16), 0.001
    return depth_m.astype(np.float32), 1.0


def apply_rgb_effects(rgb: np.ndarray, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W, 3) uint8 with the enabled effects."""
    gain = np.ones(3, np.float32)
    if cfg.exposure:
        gain *= np.float32(rng.uniform(*cfg.exposure_gain))
    if cfg.color_jitter:
        gain *= rng.uniform(*cfg.channel_gain, size=3).astype(np.float32)
    img = rgb.astype(np.float32) * gain
    if cfg.blur:
        s = rng.uniform(*cfg.blur_sigma)
        if s > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), s)
    if cfg.rgb_noise:
        img += np.float32(rng.uniform(*cfg.rgb_noise_sigma)) * standard_noise(rng, img.shape)
    img += np.float32(0.5)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)
