"""Switchable sensor effects on noise-free renders.

Depth (metres, 0 = missing): Kinect-like axial noise sigma(z) = a + b (z - 0.4)^2 (Nguyen et al.
2012: a = 1.2 mm, b = 1.9 mm/m^2), missing depth and flying pixels at depth edges, random holes and
dropout, uint16 millimetre quantisation. RGB (uint8): Gaussian noise, blur, exposure, colour jitter.

``SensorConfig.real_like()`` adds what real structured-light / ToF depth shows and clean renders
hide, each switchable and off by default: spatially correlated axial noise, a band of
flying pixels and dropouts 2 px wide at discontinuities, projector shadows (missing depth on the
background side of an occluding edge, along the baseline), holes on dark or specular (saturated)
texture, disparity quantisation (depth steps growing with z^2) and a 1-2 px misregistration of
depth against RGB (the mask, drawn on the RGB, then bleeds onto background depth).
``SensorConfig.real_capture()`` adds, on top, what changes from one capture to the next: a depth
offset and scale error of the whole image and a smooth depth distortion field.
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
    # real-like effects (SensorConfig.real_like); all off by default
    noise_correlation_px: float = 0.0            # Gaussian blur sigma of the axial noise field
    edge_band_px: int = 1                        # flying pixels / edge dropouts this far from an edge
    flying_band_px: int = 0                      # flying pixels only this close to an edge (0: edge_band_px)
    shadows: bool = False
    shadow_width_px: tuple[int, int] = (1, 5)    # projector shadow band, along +u (the baseline)
    shadow_jump_m: float = 0.01                  # depth step that casts a shadow
    texture_holes: bool = False
    dark_threshold: float = 35.0                 # grey level (0-255) below which depth may be missing
    specular_threshold: float = 250.0            # grey level above which (saturated) depth may be missing
    texture_hole_prob: float = 0.6
    disparity_quantization: bool = False
    focal_baseline_px_m: float = 43.5            # f (580 px) x baseline (0.075 m), Kinect v1
    disparity_step_px: float = 0.125             # 1/8 px sub-pixel disparity
    misregistration_px: tuple[int, int] = (0, 0)  # |shift| of depth against RGB, pixels
    # per-capture effects (SensorConfig.real_capture); all off by default. One draw per image:
    # what makes two captures of one object disagree with each other, not just with the mesh.
    depth_bias_mm: float = 0.0                   # std of a depth offset of the whole image, mm
    depth_scale_std: float = 0.0                 # std of a relative depth scale error, z -> z (1 + e)
    warp_mm: tuple[float, float] = (0.0, 0.0)    # std of a smooth depth distortion field, mm, drawn in this range
    warp_cell_frac: float = 0.2                  # the field's correlation length / image width

    @classmethod
    def real_like(cls) -> "SensorConfig":
        """Every effect on, at the strengths measured on real YCB-Video (Kinect-style) frames against
        their ground-truth renders (examples/real_sensor_study.py, docs/real_queries.md): smooth
        axial noise, a 4 px band of dropouts and flying pixels at depth edges, few texture holes,
        1-3 px depth-to-colour misregistration."""
        return cls(noise_scale=(1.0, 2.0), noise_correlation_px=4.0, edge_band_px=4, flying_prob=0.3,
                   edge_dropout_prob=0.9, shadows=True, texture_holes=True, texture_hole_prob=0.2,
                   dark_threshold=20.0, disparity_quantization=True, misregistration_px=(1, 3), max_holes=4,
                   dropout_prob=0.005)

    @classmethod
    def real_capture(cls) -> "SensorConfig":
        """``real_like()`` plus what differs from one real capture to the next (measured on the
        YCB-Video frames of data_samples/real against their ground-truth renders,
        examples/real_sensor_study.py, docs/benchmarks.md): a per-capture depth offset and scale
        error and a smooth depth distortion (residuals correlated over tens of pixels); the fine
        noise lowered and flying pixels kept to 2 px from an edge (real residuals are smooth 3 px
        inside the rim), dropouts 5 px deep, a 1-2 px misregistration."""
        cfg = cls.real_like()
        cfg.noise_scale = (0.4, 0.9)
        cfg.edge_band_px = 5
        cfg.flying_band_px = 2
        cfg.flying_prob = 0.5
        cfg.misregistration_px = (1, 2)
        cfg.depth_bias_mm = 2.0
        cfg.depth_scale_std = 0.002
        cfg.warp_mm = (1.0, 3.0)
        return cfg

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


def depth_edges(depth_m: np.ndarray, rel_threshold: float = 0.03, kernel: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels whose neighbourhood (``kernel``, default 3x3) spans a depth jump >
    rel_threshold x depth."""
    return _edges_and_range(depth_m, rel_threshold, kernel)[0]


def _edges_and_range(depth_m: np.ndarray, rel_threshold: float = 0.03, kernel: np.ndarray | None = None):
    """-> (depth_edges (H, W) bool, largest and smallest valid depth in each pixel's neighbourhood
    (H, W) float32 metres; the smallest is 1e4 where the neighbourhood has no depth)."""
    kernel = np.ones((3, 3), np.uint8) if kernel is None else kernel
    valid = depth_m > 0
    hi = cv2.dilate(np.where(valid, depth_m, 0).astype(np.float32, copy=False), kernel)
    lo = cv2.erode(np.where(valid, depth_m, 1e4).astype(np.float32, copy=False), kernel)
    edges = valid & ((hi - lo) > rel_threshold * np.maximum(depth_m, 1e-3)) & (lo < 1e3)
    return edges, hi, lo


def shift_image(img: np.ndarray, du: int, dv: int, fill=0) -> np.ndarray:
    """(H, W, ...) -> the image moved by (du, dv) pixels (content at (u, v) goes to (u+du, v+dv)),
    uncovered pixels set to ``fill``."""
    out = np.full_like(img, fill)
    H, W = img.shape[:2]
    src_v, dst_v = slice(max(0, -dv), H - max(0, dv)), slice(max(0, dv), H - max(0, -dv))
    src_u, dst_u = slice(max(0, -du), W - max(0, du)), slice(max(0, du), W - max(0, -du))
    out[dst_v, dst_u] = img[src_v, src_u]
    return out


def misregistration_shift(rng: np.random.Generator, cfg: SensorConfig) -> tuple[int, int]:
    """(du, dv) integer pixels with max(|du|, |dv|) drawn in cfg.misregistration_px (0, 0 when off)."""
    lo, hi = cfg.misregistration_px
    if hi <= 0:
        return 0, 0
    size = int(rng.integers(max(lo, 1), hi + 1))
    angle = rng.uniform(0, 2 * np.pi)
    du, dv = int(round(size * np.cos(angle))), int(round(size * np.sin(angle)))
    return (du, dv) if (du, dv) != (0, 0) else (size, 0)


def projector_shadow(depth_m: np.ndarray, width_px: int, jump_m: float) -> np.ndarray:
    """(H, W) bool: pixels within ``width_px`` along +u behind a nearer surface edge (depth step
    > ``jump_m`` m): the background the projector cannot light beside an occluding edge."""
    valid = depth_m > 0
    shadow = np.zeros(depth_m.shape, dtype=bool)
    for s in range(1, int(width_px) + 1):
        left = np.full_like(depth_m, np.inf)
        left[:, s:] = np.where(valid[:, :-s], depth_m[:, :-s], np.inf)
        shadow |= valid & (left < depth_m - jump_m)
    return shadow


def texture_hole_mask(rgb: np.ndarray, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """(H, W) bool: pixels of dark or saturated texture that lose their depth (each region's
    pixels with probability cfg.texture_hole_prob, decided per 4x4 block so holes are blobs)."""
    grey = rgb.astype(np.float32).mean(axis=2)
    bad = (grey < cfg.dark_threshold) | (grey > cfg.specular_threshold)
    H, W = grey.shape
    blocks = rng.uniform(size=((H + 3) // 4, (W + 3) // 4)) < cfg.texture_hole_prob
    return bad & np.repeat(np.repeat(blocks, 4, axis=0), 4, axis=1)[:H, :W]


def quantize_disparity(depth_m: np.ndarray, focal_baseline_px_m: float, step_px: float) -> np.ndarray:
    """Depth (m) -> depth rounded to the disparity grid d = f b / z in steps of ``step_px``: the
    depth step grows as z^2 step / (f b) (2.9 mm at 1 m for a Kinect v1)."""
    out = depth_m.copy()
    ok = depth_m > 0
    disparity = np.round(focal_baseline_px_m / depth_m[ok] / step_px) * step_px
    out[ok] = focal_baseline_px_m / np.maximum(disparity, step_px)
    return out


def per_capture_distortion(depth_m: np.ndarray, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """(H, W) float32 metres (0 = missing) -> the same image with the per-capture effects of
    ``cfg``: z (1 + e) + b + w(u, v), e ~ N(0, depth_scale_std), b ~ N(0, depth_bias_mm) (both
    clipped at 3 std) and w a smooth random field (bicubic over a grid of cells warp_cell_frac x
    the image width) of std drawn in warp_mm. Draws nothing for an effect that is off."""
    d = depth_m
    valid = d > 0
    H, W = d.shape
    if cfg.depth_scale_std > 0:
        e = float(np.clip(rng.normal(0.0, cfg.depth_scale_std), -3 * cfg.depth_scale_std, 3 * cfg.depth_scale_std))
        d = d * np.float32(1.0 + e)
    if cfg.depth_bias_mm > 0:
        b = float(np.clip(rng.normal(0.0, cfg.depth_bias_mm), -3 * cfg.depth_bias_mm, 3 * cfg.depth_bias_mm))
        d = d + np.float32(b / 1000.0)
    if cfg.warp_mm[1] > 0:
        cell = max(cfg.warp_cell_frac * W, 2.0)
        grid = rng.standard_normal((int(np.ceil(H / cell)) + 2, int(np.ceil(W / cell)) + 2)).astype(np.float32)
        field = cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
        field *= np.float32(rng.uniform(*cfg.warp_mm) / 1000.0 / max(float(field.std()), 1e-6))
        d = d + field
    return np.where(valid, np.maximum(d, 0), 0).astype(np.float32)


def _has_per_capture(cfg: SensorConfig) -> bool:
    return cfg.depth_bias_mm > 0 or cfg.depth_scale_std > 0 or cfg.warp_mm[1] > 0


def apply_depth_effects(depth_m: np.ndarray, rng: np.random.Generator, cfg: SensorConfig,
                        rgb: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float metres -> (H, W) float32 metres with the enabled effects (0 = missing).
    rgb (H, W, 3) uint8, the registered colour image: needed by texture_holes (skipped without)."""
    d = np.array(depth_m, np.float32, copy=True)
    du, dv = misregistration_shift(rng, cfg)
    if (du, dv) != (0, 0):
        d = shift_image(d, du, dv)
    if cfg.texture_holes and rgb is not None:
        holes = shift_image(texture_hole_mask(rgb, rng, cfg), du, dv, False)
        d[holes] = 0
    if cfg.shadows:
        width = int(rng.integers(cfg.shadow_width_px[0], cfg.shadow_width_px[1] + 1))
        d[projector_shadow(d, width, cfg.shadow_jump_m)] = 0
    flat = d.reshape(-1)
    if cfg.flying_pixels or cfg.edge_dropout:
        k = np.ones((2 * cfg.edge_band_px + 1,) * 2, np.uint8)
        edges, hi, lo = _edges_and_range(d, kernel=k)
        edge_idx = np.flatnonzero(edges)  # sparse: draw random numbers for these only
        u = rng.uniform(size=len(edge_idx))
        near = None   # edge pixels close enough for flying pixels (None: all of them)
        if cfg.flying_pixels and 0 < cfg.flying_band_px < cfg.edge_band_px:
            kf = np.ones((2 * cfg.flying_band_px + 1,) * 2, np.uint8)
            near = _edges_and_range(d, kernel=kf)[0].reshape(-1)[edge_idx]
        if cfg.flying_pixels:
            hi, lo = hi.reshape(-1), lo.reshape(-1)
            fly = edge_idx[(u < cfg.flying_prob) if near is None else (u < cfg.flying_prob) & near]
            alpha = rng.uniform(size=len(fly)).astype(np.float32)
            flat[fly] = lo[fly] + alpha * (hi[fly] - lo[fly])
        if cfg.edge_dropout:
            start = cfg.flying_prob if cfg.flying_pixels else 0.0
            drop = (u >= start) & (u < start + (1 - start) * cfg.edge_dropout_prob)
            if near is not None:   # beyond the flying band: dropouts alone
                drop = np.where(near, drop, u < cfg.edge_dropout_prob)
            flat[edge_idx[drop]] = 0
    if cfg.axial_noise:
        scale = rng.uniform(*cfg.noise_scale)
        noise = standard_noise(rng, d.shape)
        if cfg.noise_correlation_px > 0:   # correlated field, rescaled to unit variance
            s = float(cfg.noise_correlation_px)
            noise = cv2.GaussianBlur(noise, (0, 0), s) * np.float32(2.0 * np.sqrt(np.pi) * s)
        d = (d + scale * axial_sigma_m(d) * noise) * (d > 0)
        flat = d.reshape(-1)
    if _has_per_capture(cfg):
        d = per_capture_distortion(d, rng, cfg)
        flat = d.reshape(-1)
    if cfg.disparity_quantization:
        d = quantize_disparity(d, cfg.focal_baseline_px_m, cfg.disparity_step_px).astype(np.float32)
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
    img = rgb.astype(np.float32)
    rows = img.reshape(img.shape[0], -1)  # a view; the gain tiled along rows, the same products ~10x faster
    rows *= np.tile(gain, img.shape[1])   # than broadcasting over the length-3 channel axis
    if cfg.blur:
        s = rng.uniform(*cfg.blur_sigma)
        if s > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), s)
    if cfg.rgb_noise:
        img += np.float32(rng.uniform(*cfg.rgb_noise_sigma)) * standard_noise(rng, img.shape)
    img += np.float32(0.5)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)
