"""Procedural textures: (S, S, 3) float32 RGB images in [0, 1], deterministic from a numpy Generator.

Kinds: "noise" (fractal value noise), "stripes", "checkers", "blobs", "label" (printed-product
look: base colour, a contrasting panel, text-like bars, a logo disc), and the two kinds that keep a
surface of revolution symmetric: "plain" (one colour) and "bands" (colour depends on the texture
row only, i.e. along a primitive's axis).
"""
from __future__ import annotations

import colorsys

import cv2
import numpy as np

TEXTURE_KINDS = ("noise", "stripes", "checkers", "blobs", "label", "plain", "bands")
SYMMETRY_PRESERVING_KINDS = ("plain", "bands")


def random_color(rng: np.random.Generator, saturation=(0.2, 1.0), value=(0.25, 1.0)) -> np.ndarray:
    """(3,) float32 RGB in [0, 1] from a random hue and the given saturation/value ranges."""
    h = rng.uniform()
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    return np.array(colorsys.hsv_to_rgb(h, s, v), dtype=np.float32)


def value_noise(rng: np.random.Generator, size: int, octaves: int = 4, base_cells: int = 4) -> np.ndarray:
    """(size, size) float32 fractal value noise in [0, 1] (bicubic-upsampled random grids)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2 ** o
        grid = rng.uniform(size=(cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _two_colors(rng):
    c0 = random_color(rng)
    c1 = random_color(rng)
    if np.abs(c0 - c1).sum() < 0.4:
        c1 = 1.0 - c0
    return c0, c1


def _mix(t: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    return (c0[None, None] * (1 - t[..., None]) + c1[None, None] * t[..., None]).astype(np.float32)


def make_texture(rng: np.random.Generator, kind: str | None = None, size: int = 128) -> np.ndarray:
    """(size, size, 3) float32 RGB texture in [0, 1] of the given kind (random kind if None)."""
    if kind is None:
        kind = str(rng.choice(TEXTURE_KINDS, p=[0.2, 0.15, 0.12, 0.15, 0.2, 0.08, 0.1]))
    if kind not in TEXTURE_KINDS:
        raise ValueError(f"kind: expected one of {TEXTURE_KINDS}, got {kind!r}")
    c0, c1 = _two_colors(rng)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == "plain":
        return np.broadcast_to(c0, (size, size, 3)).astype(np.float32).copy()
    if kind == "bands":
        n = rng.integers(2, 6)
        edges = np.sort(rng.uniform(0, 1, n))
        band = np.searchsorted(edges, yy[:, 0])
        colors = np.stack([random_color(rng) for _ in range(n + 1)])
        rows = colors[band]
        return np.repeat(rows[:, None, :], size, axis=1).astype(np.float32)
    if kind == "noise":
        t = value_noise(rng, size, octaves=int(rng.integers(3, 6)), base_cells=int(rng.integers(2, 8)))
        tex = _mix(t, c0, c1)
    elif kind == "stripes":
        angle = rng.uniform(0, np.pi)
        freq = rng.uniform(3, 12)
        s = np.cos(angle) * xx + np.sin(angle) * yy
        t = (np.sin(2 * np.pi * freq * s) > rng.uniform(-0.5, 0.5)).astype(np.float32)
        tex = _mix(t, c0, c1)
    elif kind == "checkers":
        n = rng.integers(3, 12)
        t = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
        tex = _mix(t, c0, c1)
    elif kind == "blobs":
        tex = _mix(value_noise(rng, size, 2, 2) * 0.3, c0, c0 * 0.7)
        for _ in range(int(rng.integers(4, 14))):
            c = tuple(int(x) for x in rng.integers(0, size, 2))
            axes = tuple(int(x) for x in rng.integers(size // 20 + 1, size // 5 + 2, 2))
            cv2.ellipse(tex, c, axes, float(rng.uniform(0, 180)), 0, 360,
                        tuple(float(x) for x in random_color(rng)), -1)
    else:  # label
        tex = _mix(value_noise(rng, size, 3, 4) * 0.15, c0, c0 * 0.8)
        x0, y0 = rng.uniform(0.05, 0.35, 2)
        x1, y1 = rng.uniform(0.65, 0.95, 2)
        p0, p1 = (int(x0 * size), int(y0 * size)), (int(x1 * size), int(y1 * size))
        cv2.rectangle(tex, p0, p1, tuple(float(x) for x in c1), -1)
        ink = tuple(float(x) for x in (c0 * 0.3 if c1.mean() > 0.5 else np.clip(c1 + 0.6, 0, 1)))
        n_lines = int(rng.integers(2, 6))
        for i in range(n_lines):
            ly = p0[1] + (i + 1) * (p1[1] - p0[1]) // (n_lines + 1)
            lx1 = p0[0] + int((p1[0] - p0[0]) * rng.uniform(0.4, 0.9))
            cv2.rectangle(tex, (p0[0] + 3, ly - 1), (lx1, ly + 1), ink, -1)
        cv2.circle(tex, (int(rng.uniform(0.2, 0.8) * size), int(rng.uniform(0.2, 0.8) * size)),
                   int(size * rng.uniform(0.04, 0.12)), tuple(float(x) for x in random_color(rng)), -1)
    return np.clip(tex, 0, 1).astype(np.float32)


def texture_atlas(tiles: list[np.ndarray]) -> np.ndarray:
    """Concatenate n (S, S, 3) tiles side by side -> (S, n S, 3); tile i covers u in [i/n, (i+1)/n]."""
    return np.concatenate(tiles, axis=1)


def sample_texture(texture: np.ndarray, uv: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Bilinear lookup. texture (Ht, Wt, 3) float32, uv (N, 2) with OBJ convention (v = 0 at the
    bottom row) -> (N, 3) float32. ``wrap`` tiles the texture with mirrored repeats (seamless)."""
    uv = np.asarray(uv, np.float32)
    if wrap:
        uv = 1 - np.abs(np.mod(uv, 2.0) - 1)
    h, w = texture.shape[:2]
    n = len(uv)
    if n == 0:
        return np.zeros((0, texture.shape[2]), np.float32)
    cols = 1024  # OpenCV maps must stay below 32767 pixels per side
    rows = -(-n // cols)
    map_x = np.zeros(rows * cols, np.float32)
    map_y = np.zeros(rows * cols, np.float32)
    map_x[:n] = uv[:, 0] * w - 0.5
    map_y[:n] = (1.0 - uv[:, 1]) * h - 0.5
    border = cv2.BORDER_REFLECT if wrap else cv2.BORDER_REPLICATE
    out = cv2.remap(np.ascontiguousarray(texture, np.float32), map_x.reshape(rows, cols),
                    map_y.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(-1, texture.shape[2])[:n]
