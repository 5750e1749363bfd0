"""Observation: one RGB-D view of an object (image, depth, intrinsics, object mask).

Units: ``depth_scale`` is METRES PER DEPTH UNIT (0.001 for millimetre PNGs, 1.0 for float
metres). Open3D's ``depth_scale`` is the inverse (units per metre) and BOP's is millimetres per
unit; the conversions happen here, once (``from_open3d``, ``from_files`` with a camera.json).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from regtool.errors import InputError
from regtool.geometry.camera import mask_bounds
from regtool.scales import MAX_OBJECT_SPAN_M

MIN_MASK_PIXELS = 30
MIN_MEDIAN_DEPTH_M = 0.02
MAX_MEDIAN_DEPTH_M = 50.0


def _as_K(K, name: str = "K") -> np.ndarray:
    """Intrinsics as (3, 3) float64 from a 3x3 array or (fx, fy, cx, cy); validated."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a (3, 3) intrinsics matrix or fx, fy, cx, cy") from exc
    if K.shape == (4,):
        fx, fy, cx, cy = K
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    elif K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise InputError(f"{name}: expected shape (3, 3) or 4 values fx, fy, cx, cy, got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name}: contains NaN or inf")
    if abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9:
        if abs(K[0, 2]) < 1e-9 and abs(K[1, 2]) < 1e-9:
            raise InputError(f"{name}: looks transposed (principal point in the last row); pass K, not K.T")
        raise InputError(f"{name}: the last row must be [0, 0, 1], got {K[2].tolist()}")
    if abs(K[2, 2] - 1.0) > 1e-9:
        raise InputError(f"{name}: K[2, 2] must be 1, got {K[2, 2]}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{name}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _as_mask(mask, shape, name: str = "mask") -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim == 3 and mask.shape[2] in (1, 3, 4):
        mask = mask[..., 0]
    if mask.shape != shape:
        raise InputError(f"{name}: shape {mask.shape} does not match the depth image {shape}")
    if mask.dtype == bool:
        return mask.copy()
    if not np.issubdtype(mask.dtype, np.number):
        raise InputError(f"{name}: expected bool or 0/255 values, got dtype {mask.dtype}")
    if not np.all(np.isfinite(mask)):
        raise InputError(f"{name}: contains NaN or inf")
    top = float(mask.max()) if mask.size else 0.0
    if 1 < top <= 127:      # a label image (ids 0..n), which the 0/255 threshold would empty
        raise InputError(f"{name}: values 0 to {top:g}; expected bool, 0/1 or 0/255 (above 127 is the "
                         f"object): for a label image pass (labels == object_id)")
    return mask > (127 if top > 1 else 0)


@dataclass
class Observation:
    """One RGB-D view with an object mask.

    rgb: (H, W, 3) uint8 RGB or None (geometry-only methods); depth: (H, W) uint16 or float in raw
    sensor units (0, NaN and inf mean missing); K: (3, 3) pinhole intrinsics in pixels,
    (fx, fy, cx, cy), or the path of a BOP/SAM-6D camera.json (``read_camera_json``; stored as
    the (3, 3) matrix); mask: (H, W) bool, 0/1 or 0/255 (None: every pixel with depth); depth_scale:
    metres per depth unit (None: the camera.json's ``depth_scale`` when K is one that has it,
    else 0.001).
    """

    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    K: np.ndarray | None = None
    mask: np.ndarray | None = None
    depth_scale: float | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.depth is None:
            raise InputError("depth: required, an (H, W) depth image")
        depth = np.asarray(self.depth)
        if depth.ndim == 3 and depth.shape[2] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2:
            raise InputError(f"depth: expected an (H, W) image, got shape {depth.shape}")
        if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
            raise InputError(f"depth: expected uint16 or float values, got dtype {depth.dtype}")
        self.depth = depth
        if self.K is None:
            raise InputError("K: required, (3, 3) intrinsics")
        if isinstance(self.K, (str, os.PathLike)):
            self.K, json_scale = read_camera_json(self.K)
            if self.depth_scale is None:
                self.depth_scale = json_scale
        self.K = _as_K(self.K)
        if self.depth_scale is None:
            self.depth_scale = 0.001
        try:
            scale = float(self.depth_scale)
        except (TypeError, ValueError) as exc:
            raise InputError("depth_scale: expected a positive number (metres per depth unit)") from exc
        if not np.isfinite(scale) or scale <= 0:
            raise InputError(f"depth_scale: expected a positive finite number (metres per unit), got {self.depth_scale}")
        self.depth_scale = scale
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
                raise InputError(f"rgb: expected (H, W, 3) uint8 RGB, got shape {rgb.shape}")
            if rgb.shape[:2] != depth.shape:
                raise InputError(f"rgb: size {rgb.shape[:2]} does not match depth {depth.shape}")
            if rgb.dtype != np.uint8:
                raise InputError(
                    f"rgb: expected uint8 RGB values 0-255, got dtype {rgb.dtype} "
                    "(convert float images with (img * 255).astype(np.uint8), and BGR to RGB)")
            self.rgb = np.ascontiguousarray(rgb[..., :3])
        if self.mask is None:
            self.mask = self.valid_depth()
        else:
            self.mask = _as_mask(self.mask, depth.shape)
        n_mask = int(self.mask.sum())
        if n_mask < MIN_MASK_PIXELS:
            raise InputError(f"mask: {n_mask} pixels; expected at least {MIN_MASK_PIXELS} object pixels")
        valid = self.valid_depth() & self.mask
        if valid.sum() < MIN_MASK_PIXELS:
            raise InputError(
                f"depth: only {int(valid.sum())} pixels with valid depth inside the mask "
                f"(need {MIN_MASK_PIXELS}); check that depth and mask are aligned")
        z = np.median(self.depth[valid].astype(np.float64)) * self.depth_scale
        if z < MIN_MEDIAN_DEPTH_M or z > MAX_MEDIAN_DEPTH_M:
            raise InputError(
                f"depth_scale: with depth_scale={self.depth_scale} the object's median depth is {z:.6g} m, "
                f"outside [{MIN_MEDIAN_DEPTH_M}, {MAX_MEDIAN_DEPTH_M}] m. depth_scale is METRES PER UNIT: "
                "0.001 for millimetre PNGs, 1.0 for float metres")
        x0, y0, x1, y1 = self.bbox()
        span_x, span_y = (x1 - x0) * z / self.K[0, 0], (y1 - y0) * z / self.K[1, 1]
        if max(span_x, span_y) > MAX_OBJECT_SPAN_M:
            raise InputError(
                f"K: with fx={self.K[0, 0]:.6g}, fy={self.K[1, 1]:.6g} px the mask spans {span_x:.3g} x "
                f"{span_y:.3g} m at the object's median depth {z:.3g} m (at most {MAX_OBJECT_SPAN_M:g} m): "
                "focal lengths are in pixels")

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    def valid_depth(self) -> np.ndarray:
        """(H, W) bool: finite, positive depth."""
        d = self.depth
        if np.issubdtype(d.dtype, np.floating):
            return np.isfinite(d) & (d > 0)
        return d > 0

    @property
    def depth_m(self) -> np.ndarray:
        """(H, W) float64 depth in metres, 0 where missing."""
        d = self.depth.astype(np.float64) * self.depth_scale
        d[~self.valid_depth()] = 0.0
        return d

    def with_mask(self, mask) -> "Observation":
        """A copy with another mask."""
        return Observation(rgb=self.rgb, depth=self.depth, K=self.K, mask=mask,
                           depth_scale=self.depth_scale, meta=dict(self.meta))

    def bbox(self) -> tuple[int, int, int, int]:
        """Mask bounding box (x0, y0, x1, y1), pixels, x1/y1 exclusive."""
        r0, r1, c0, c1 = mask_bounds(self.mask)
        return c0, r0, c1, r1

    def crop(self, margin: float = 0.1) -> tuple["Observation", np.ndarray]:
        """Crop to the mask box enlarged by ``margin`` of its size.

        Returns the cropped Observation (intrinsics shifted) and the (2,) pixel offset (x0, y0).
        """
        x0, y0, x1, y1 = self.bbox()
        mx, my = int((x1 - x0) * margin), int((y1 - y0) * margin)
        x0, y0 = max(0, x0 - mx), max(0, y0 - my)
        x1, y1 = min(self.width, x1 + mx), min(self.height, y1 + my)
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        rgb = None if self.rgb is None else self.rgb[y0:y1, x0:x1]
        obs = Observation(rgb=rgb, depth=self.depth[y0:y1, x0:x1], K=K, mask=self.mask[y0:y1, x0:x1],
                          depth_scale=self.depth_scale, meta=dict(self.meta))
        return obs, np.array([x0, y0])

    def mask_from_box(self, box, grabcut: bool = False, **options) -> "Observation":
        """A copy whose mask comes from a 2D box (x0, y0, x1, y1): dominant plane removed,
        largest depth-connected component kept, optionally refined by GrabCut.
        See ``regtool.masks.mask_from_box`` for the options."""
        from regtool.masks import mask_from_box

        return self.with_mask(mask_from_box(self, box, grabcut=grabcut, **options))

    def to_point_cloud(self, mask: np.ndarray | None = None):
        """Back-project the masked valid depth to an Open3D PointCloud (metres, camera frame), colours in [0, 1]."""
        from regtool._o3d import o3d
        from regtool.geometry.camera import backproject

        sel = self.valid_depth() & (self.mask if mask is None else mask)
        points, pixels = backproject(self.depth_m, self.K, sel)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if self.rgb is not None:
            cols = self.rgb[pixels[:, 1].astype(int), pixels[:, 0].astype(int)] / 255.0
            pcd.colors = o3d.utility.Vector3dVector(cols)
        return pcd

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_files(cls, rgb=None, depth=None, mask=None, K=None, depth_scale=None,
                   image_id: int | None = None) -> "Observation":
        """Load from files. rgb: PNG/JPG (read as RGB); depth: PNG (uint16), EXR or NPY; mask: PNG
        (non-zero = object) or NPY; K: (3, 3), (fx, fy, cx, cy) or a path to a BOP/SAM-6D camera.json
        (``cam_K`` and optionally ``depth_scale`` in mm per unit; a BOP scene_camera.json needs
        ``image_id``). depth_scale: metres per unit; if None, taken from the camera.json or 0.001.
        """
        if depth is None:
            raise InputError("depth: a depth file path is required")
        if isinstance(K, (str, os.PathLike)):
            K, json_scale = read_camera_json(K, image_id)
            if depth_scale is None:
                depth_scale = json_scale
        depth_arr = _read_depth(depth)
        if depth_scale is None:
            depth_scale = 1.0 if np.issubdtype(depth_arr.dtype, np.floating) else 0.001
        rgb_arr = None if rgb is None else _read_rgb(rgb)
        mask_arr = None if mask is None else _read_mask(mask)
        return cls(rgb=rgb_arr, depth=depth_arr, K=K, mask=mask_arr, depth_scale=depth_scale)

    @classmethod
    def from_open3d(cls, rgbd, intrinsic, mask=None, o3d_depth_scale: float = 1000.0) -> "Observation":
        """From an ``open3d.geometry.RGBDImage`` and a PinholeCameraIntrinsic or (3, 3) K.

        Open3D's RGBD helper stores depth as float METRES (already divided by its depth_scale,
        units per metre, and truncated at depth_trunc) and, by default, colour as a single float
        intensity channel. Float depth is taken as metres; a raw integer depth image is converted
        with ``1 / o3d_depth_scale``. Grey colour is replicated to three channels and flagged in
        ``meta["rgb_is_grey"]``: pass ``convert_rgb_to_intensity=False`` to Open3D to keep colour.
        """
        if hasattr(intrinsic, "intrinsic_matrix"):
            K = np.asarray(intrinsic.intrinsic_matrix)
        else:
            K = intrinsic
        depth = np.asarray(rgbd.depth)
        if np.issubdtype(depth.dtype, np.floating):
            scale = 1.0
        else:
            if not o3d_depth_scale or o3d_depth_scale <= 0:
                raise InputError("o3d_depth_scale: Open3D's depth scale (units per metre) must be positive")
            scale = 1.0 / float(o3d_depth_scale)
        color = np.asarray(rgbd.color)
        meta = {}
        if color.size == 0:
            rgb = None
        else:
            if np.issubdtype(color.dtype, np.floating):
                color = np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)
            if color.ndim == 2:
                color = np.repeat(color[..., None], 3, axis=2)
                meta["rgb_is_grey"] = True
            rgb = color
        obs = cls(rgb=rgb, depth=depth, K=K, mask=mask, depth_scale=scale)
        obs.meta.update(meta)
        return obs


def read_camera_json(path, image_id: int | None = None) -> tuple[np.ndarray, float | None]:
    """Read (K (3, 3), depth_scale in METRES per unit or None) from a BOP/SAM-6D camera.json.

    Accepts {"cam_K": [...9], "depth_scale": mm_per_unit}, BOP's camera.json
    {"fx", "fy", "cx", "cy", "depth_scale"}, or a scene_camera.json keyed by image id.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError(f"K: camera file {path} does not exist") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"K: {path} is not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"K: {path} holds a JSON {type(data).__name__}, not a camera object with 'cam_K'")
    if "cam_K" not in data and "fx" not in data:
        keys = sorted(data.keys(), key=str)
        if image_id is None:
            if len(keys) != 1:
                raise InputError(f"K: {path} holds several images; pass image_id to Observation.from_files "
                                 f"(one of {keys[:5]}...)")
            image_id = keys[0]
        if str(image_id) not in data:
            raise InputError(f"K: {path} has no entry for image_id {image_id}")
        data = data[str(image_id)]
    if not isinstance(data, dict):
        raise InputError(f"K: {path}'s entry for image_id {image_id} is not a camera object")
    if "cam_K" in data:
        try:
            K = np.asarray(data["cam_K"], dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError) as exc:
            raise InputError(f"K: {path}'s cam_K is not 9 numbers ({exc})") from exc
    elif all(k in data for k in ("fx", "fy", "cx", "cy")):
        K = np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1.0]])
    else:
        raise InputError(f"K: {path} has neither 'cam_K' nor fx/fy/cx/cy")
    scale_mm = data.get("depth_scale")
    if scale_mm is not None and (isinstance(scale_mm, bool) or not isinstance(scale_mm, (int, float))):
        raise InputError(f"K: {path}'s depth_scale must be a number (mm per unit), got {scale_mm!r}")
    return K, (None if scale_mm is None else float(scale_mm) * 1e-3)


def _imread(path, flags):
    import cv2

    path = Path(path)
    if not path.exists():
        raise InputError(f"file {path} does not exist")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(f"file {path} could not be read as an image")
    return img


def _read_rgb(path_or_array) -> np.ndarray:
    if isinstance(path_or_array, np.ndarray):
        return path_or_array
    import cv2

    img = _imread(path_or_array, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_depth(path_or_array) -> np.ndarray:
    if isinstance(path_or_array, np.ndarray):
        return path_or_array
    path = Path(path_or_array)
    if path.suffix.lower() == ".npy":
        if not path.exists():
            raise InputError(f"depth: file {path} does not exist")
        return np.load(path)
    if path.suffix.lower() == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    import cv2

    img = _imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[..., 0]
    return img


def _read_mask(path_or_array) -> np.ndarray:
    if isinstance(path_or_array, np.ndarray):
        return path_or_array
    path = Path(path_or_array)
    if path.suffix.lower() == ".npy":
        return np.load(path)
    import cv2

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img.max(axis=2)
    return img > 0
