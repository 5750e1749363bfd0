"""Mask perturbations, (H, W) bool -> (H, W) bool, sizes relative to sqrt(mask area) (scale-free).

challenging_dilation: the paper's protocol, a random morphological dilation.
mild_mask_noise: segmenter-like noise (small erosion or dilation plus boundary jitter).
"""
from __future__ import annotations

import cv2
import numpy as np


def _disk(radius: int) -> np.ndarray:
    r = max(int(radius), 0)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def dilate(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """Dilation by a disk of the given radius (pixels)."""
    if radius_px < 0.5:
        return mask.copy()
    return cv2.dilate(mask.astype(np.uint8), _disk(round(radius_px))) > 0


def erode(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """Erosion by a disk of the given radius (pixels)."""
    if radius_px < 0.5:
        return mask.copy()
    return cv2.erode(mask.astype(np.uint8), _disk(round(radius_px))) > 0


def challenging_dilation(mask: np.ndarray, rng: np.random.Generator,
                         fraction: tuple[float, float] = (0.05, 0.25)) -> tuple[np.ndarray, float]:
    """Dilate by radius = f sqrt(area), f ~ U(fraction). Returns (mask, radius in pixels)."""
    radius = float(rng.uniform(*fraction) * np.sqrt(max(mask.sum(), 1)))
    return dilate(mask, radius), radius


def mild_mask_noise(mask: np.ndarray, rng: np.random.Generator, max_fraction: float = 0.04) -> np.ndarray:
    """Erode or dilate by up to max_fraction sqrt(area), then jitter the boundary with random
    blobs added or removed along it (like an imperfect segmenter)."""
    scale = np.sqrt(max(mask.sum(), 1))
    r = rng.uniform(0, max_fraction) * scale
    out = dilate(mask, r) if rng.uniform() < 0.5 else erode(mask, r)
    if out.sum() < 0.5 * mask.sum():
        out = mask.copy()
    boundary = np.argwhere(out ^ erode(out, 1))
    if len(boundary):
        img = out.astype(np.uint8)
        for _ in range(int(rng.integers(2, 8))):
            y, x = boundary[int(rng.integers(len(boundary)))]
            rad = max(1, int(rng.uniform(0.01, 0.05) * scale))
            cv2.circle(img, (int(x), int(y)), rad, int(rng.uniform() < 0.5), -1)
        if img.sum() >= 0.5 * mask.sum():
            out = img > 0
    return out
