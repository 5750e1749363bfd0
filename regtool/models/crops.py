"""Masked square crops around an object's mask, and per-point sampling of backbone tokens.

Pixel convention everywhere: (u, v) = (column, row) index coordinates, the centre of pixel
(u, v) sits at integer (u, v) (the convention of K and of ``PreparedView.pixels``).

    crop = crop_view(view)                         # ViewCrop: image (3, 224, 224), uv (N, 2)
    tokens = backbone(crop.image[None])            # (1, C, 14, 14)
    feats = sample_point_features(tokens, torch.from_numpy(crop.uv)[None])   # (1, N, C)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from regtool.errors import InputError
from regtool.geometry.camera import mask_bounds

CROP_SIZE = 224
BACKGROUNDS = ("zero", "keep")


@dataclass
class ViewCrop:
    """A square crop of one view, resized to ``size`` x ``size``.

    image: (3, size, size) float32 tensor, RGB in [0, 1]. affine: (2, 3) float64 mapping image
    pixels (u, v) to crop pixels: uv_crop = uv @ affine[:, :2].T + affine[:, 2].
    box: (x0, y0, side) of the square in image pixels (x0, y0 its top-left EDGE, i.e. pixel
    index - 0.5). uv: (N, 2) crop pixels of the view's points, or None.
    """

    image: torch.Tensor
    affine: np.ndarray
    box: tuple
    size: int
    uv: np.ndarray | None = None

    def to_crop(self, uv_image: np.ndarray) -> np.ndarray:
        """uv_image (N, 2) image pixels -> (N, 2) float64 crop pixels."""
        uv_image = np.asarray(uv_image, dtype=np.float64).reshape(-1, 2)
        return uv_image @ self.affine[:, :2].T + self.affine[:, 2]


def square_box(mask: np.ndarray, pad_rel: float = 0.1, min_side: float = 16.0) -> tuple[float, float, float]:
    """mask (H, W) bool -> (x0, y0, side): the square around the mask's bounding box, centred on
    it, side = max(box width, box height) x (1 + pad_rel), at least ``min_side`` pixels."""
    bounds = mask_bounds(mask)
    if bounds is None:
        raise InputError("mask: empty; the crop needs at least one object pixel")
    r0, r1, c0, c1 = bounds
    left, right = c0 - 0.5, c1 - 0.5
    top, bottom = r0 - 0.5, r1 - 0.5
    side = max(right - left, bottom - top, 1.0) * (1.0 + pad_rel)
    side = max(side, min_side)
    cx, cy = 0.5 * (left + right), 0.5 * (top + bottom)
    return float(cx - side / 2), float(cy - side / 2), float(side)


def _crop_affine(box: tuple, size: int) -> np.ndarray:
    x0, y0, side = box
    scale = size / side
    # An image pixel's left edge u - 0.5 maps to the crop edge (u - 0.5 - x0) * scale.
    return np.array([[scale, 0.0, (0.5 - x0) * scale - 0.5],
                     [0.0, scale, (0.5 - y0) * scale - 0.5]])


def masked_square_crop(rgb: np.ndarray, mask: np.ndarray, size: int = CROP_SIZE, pad_rel: float = 0.1,
                       background: str = "zero", mask_dilate_px: int = 2) -> ViewCrop:
    """rgb (H, W, 3) uint8 RGB, mask (H, W) bool -> ViewCrop of the square around the mask.

    background "zero" blacks out pixels outside the mask (dilated by ``mask_dilate_px`` to close
    the holes that depth-edge rejection leaves), "keep" keeps the scene. Outside the image: black.
    """
    import cv2

    rgb = np.asarray(rgb)
    mask = np.asarray(mask, dtype=bool)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"rgb: expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    if mask.shape != rgb.shape[:2]:
        raise InputError(f"mask: shape {mask.shape} does not match the image {rgb.shape[:2]}")
    if background not in BACKGROUNDS:
        raise InputError(f"crop_background: expected one of {list(BACKGROUNDS)}, got {background!r}")
    if not (isinstance(size, (int, np.integer)) and size >= 16):
        raise InputError(f"crop_size: expected an integer >= 16, got {size!r}")
    box = square_box(mask, pad_rel)
    affine = _crop_affine(box, int(size))
    image = rgb
    if background == "zero":
        # masked inside the pixels the warp reads only (the box and a margin for its bilinear
        # taps), the dilation on that window and the dilation's reach around it
        H, W = mask.shape
        x0, y0, side = box
        reach = max(int(mask_dilate_px), 0)
        win = (slice(max(int(np.floor(y0)) - 2, 0), min(int(np.ceil(y0 + side)) + 3, H)),
               slice(max(int(np.floor(x0)) - 2, 0), min(int(np.ceil(x0 + side)) + 3, W)))
        outer = tuple(slice(max(w.start - reach, 0), w.stop + reach) for w in win)
        keep = mask[outer].astype(np.uint8)
        if reach > 0:
            keep = cv2.dilate(keep, np.ones((2 * reach + 1,) * 2, np.uint8))
        inner = tuple(slice(w.start - o.start, w.stop - o.start) for w, o in zip(win, outer))
        image = np.zeros_like(rgb)
        window = np.ascontiguousarray(rgb[win])
        image[win] = cv2.bitwise_and(window, window, mask=np.ascontiguousarray(keep[inner]))
    warped = cv2.warpAffine(image, affine, (int(size), int(size)), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    tensor = torch.from_numpy(np.ascontiguousarray(warped)).permute(2, 0, 1).float() / 255.0
    return ViewCrop(image=tensor, affine=affine, box=box, size=int(size))


def crop_view(view, size: int = CROP_SIZE, pad_rel: float = 0.1, background: str = "zero",
              mask_dilate_px: int = 2) -> ViewCrop:
    """PreparedView (rgb, mask, pixels) -> ViewCrop whose ``uv`` (N, 2) holds the crop pixels of
    the view's points."""
    if view.rgb is None or view.mask is None or view.pixels is None:
        raise InputError("query/ref.rgb: an image-feature method needs an RGB-D Observation with rgb, "
                         "not a point cloud or rgb=None")
    crop = masked_square_crop(view.rgb, view.mask, size, pad_rel, background, mask_dilate_px)
    crop.uv = crop.to_crop(view.pixels)
    return crop


def cached_crop(view, size: int = CROP_SIZE, pad_rel: float = 0.1, background: str = "zero") -> ViewCrop:
    """``crop_view`` of a PreparedView, made once per (view, settings) and kept on the view
    (``regtool.preprocess.view_cached``); read-only for its users."""
    from regtool.preprocess import view_cached

    return view_cached(view, ("crop", int(size), float(pad_rel), background),
                       lambda: crop_view(view, size=size, pad_rel=pad_rel, background=background))


def sample_point_features(tokens: torch.Tensor, uv_crop: torch.Tensor, crop_size=CROP_SIZE) -> torch.Tensor:
    """tokens (B, C, h, w), uv_crop (B, N, 2) crop pixels (u, v) -> (B, N, C) bilinear samples.

    ``crop_size`` (int or (width, height)) is the crop in pixels that the token grid covers; token
    (i, j) covers pixels [j s, (j+1) s) with s = crop width / w, so its centre is at crop pixel
    (j + 0.5) s - 0.5. That is grid_sample with align_corners=False on the normalised coordinate
    (u + 0.5) / width * 2 - 1; points beyond the outer token centres take the border tokens.
    """
    if tokens.ndim != 4:
        raise InputError(f"tokens: expected (B, C, h, w), got {tuple(tokens.shape)}")
    if uv_crop.ndim != 3 or uv_crop.shape[-1] != 2 or uv_crop.shape[0] != tokens.shape[0]:
        raise InputError(f"uv_crop: expected (B, N, 2) with B = {tokens.shape[0]}, got {tuple(uv_crop.shape)}")
    width, height = (crop_size, crop_size) if np.isscalar(crop_size) else crop_size
    uv = uv_crop.to(device=tokens.device, dtype=tokens.dtype)
    scale = torch.tensor([2.0 / width, 2.0 / height], device=tokens.device, dtype=tokens.dtype)
    grid = ((uv + 0.5) * scale - 1.0).unsqueeze(1)                          # (B, 1, N, 2)
    sampled = F.grid_sample(tokens, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return sampled[:, :, 0].transpose(1, 2)                                 # (B, N, C)


def sampled_token_mask(uv_crop: torch.Tensor, grid_hw: tuple[int, int], crop_size=CROP_SIZE) -> torch.Tensor:
    """uv_crop (B, N, 2) crop pixels (u, v) of a view's points, grid_hw (h, w) token grid ->
    (B, h * w) bool, row-major: the tokens whose cell holds at least one point (the object's
    tokens; the cells of ``sample_point_features``: token (i, j) covers [j s, (j+1) s))."""
    h, w = int(grid_hw[0]), int(grid_hw[1])
    width, height = (crop_size, crop_size) if np.isscalar(crop_size) else crop_size
    uv = uv_crop.detach().float()
    col = (uv[..., 0] * (w / width)).floor().long().clamp(0, w - 1)
    row = (uv[..., 1] * (h / height)).floor().long().clamp(0, h - 1)
    mask = torch.zeros(uv.shape[0], h * w, dtype=torch.bool, device=uv.device)
    mask.scatter_(1, row * w + col, True)
    return mask
