"""The one point preprocessing shared by every backend and by training.

Observation -> PreparedView: valid depth inside the mask, optional mask erosion, depth-edge and
flying-pixel rejection, a median-depth gate and, for the query, an optional gate to the
reference's extent around the query's robust centre. Scales derive from the REFERENCE.
"""
from __future__ import annotations

import numbers
import threading
from dataclasses import dataclass, fields

import numpy as np

from regtool.errors import InputError
from regtool.geometry.camera import backproject, mask_bounds
from regtool.scales import MAX_OBJECT_SPAN_M, is_finite_number

MIN_POINTS = 30


@dataclass
class PreprocessOptions:
    """Point preprocessing options (pixels, metres, fractions). The two gates' lengths are
    fractions of the reference extent (``*_rel``) unless given in metres (``median_gate``,
    ``gate_radius``), which win (regtool.scales).

    Attributes:
        erosion_px: erode the mask by this many pixels (0: off); not applied where it would
            leave fewer than MIN_POINTS pixels with depth (a thin or small object)
        edge_threshold_rel: reject pixels whose depth jumps by > this x depth to a neighbour
            (not applied where it would leave fewer than MIN_POINTS pixels)
        median_gate_rel: keep |z - median z| < this x reference extent
        median_gate: the same in metres
        gate_query_to_ref: keep query points within gate_radius_rel x ref extent of its centre
        gate_radius_rel: that gate's radius, x reference extent
        gate_radius: the same in metres
    """

    erosion_px: int = 1
    edge_threshold_rel: float = 0.03
    median_gate_rel: float = 1.5
    median_gate: float | None = None
    gate_query_to_ref: bool = True
    gate_radius_rel: float = 1.0
    gate_radius: float | None = None

    def __post_init__(self):
        from regtool.scales import check_metric_options

        try:
            check_metric_options(self, ("median_gate", "gate_radius"))
        except ValueError as exc:
            raise InputError(f"preprocess: {exc}") from exc
        if isinstance(self.erosion_px, bool) or not isinstance(self.erosion_px, numbers.Integral) or self.erosion_px < 0:
            raise InputError(f"preprocess: erosion_px: expected a non-negative integer (0: off), got {self.erosion_px!r}")
        for name in ("edge_threshold_rel", "median_gate_rel", "gate_radius_rel"):
            value = getattr(self, name)
            off_allowed = name != "gate_radius_rel"
            if not is_finite_number(value) or value < 0 or (value == 0 and not off_allowed):
                wanted = "a non-negative number (0: off)" if off_allowed else "a positive number"
                raise InputError(f"preprocess: {name}: expected {wanted}, got {value!r}")
        if not isinstance(self.gate_query_to_ref, (bool, np.bool_)):
            raise InputError(f"preprocess: gate_query_to_ref: expected True or False, got {self.gate_query_to_ref!r}")

    @classmethod
    def from_any(cls, value) -> "PreprocessOptions":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            names = {f.name for f in fields(cls)}
            unknown = set(value) - names
            if unknown:
                raise InputError(f"preprocess: unknown option(s) {sorted(unknown)}; valid: {sorted(names)}")
            return cls(**value)
        raise InputError(f"preprocess: expected a dict or PreprocessOptions, got {type(value).__name__}")


@dataclass
class PreparedView:
    """Points of one view after preprocessing.

    points (N, 3) float64 metres, camera frame; pixels (N, 2) float64 (u = column, v = row) or
    None for point-cloud input; colors (N, 3) float64 in [0, 1] or None; normals (N, 3) or None;
    mask (H, W) bool final mask (None for point-cloud input); rgb (H, W, 3) uint8 or None;
    K (3, 3) or None; extent: robust diameter of the points (m); centre (3,) robust centre (m).
    """

    points: np.ndarray
    pixels: np.ndarray | None = None
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    mask: np.ndarray | None = None
    rgb: np.ndarray | None = None
    K: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    extent: float = 0.0
    centre: np.ndarray | None = None

    def point_cloud(self, indices: np.ndarray | None = None):
        """Open3D PointCloud of (a subset of) the points, with colours and normals when present."""
        from regtool._o3d import o3d

        sel = slice(None) if indices is None else indices
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points[sel]))
        if self.colors is not None:
            pcd.colors = o3d.utility.Vector3dVector(self.colors[sel])
        if self.normals is not None:
            pcd.normals = o3d.utility.Vector3dVector(self.normals[sel])
        return pcd


class KeyedCache:
    """key -> value, each built once (one lock per key, so different keys build concurrently)."""

    def __init__(self):
        self._values: dict = {}
        self._locks: dict = {}
        self._lock = threading.Lock()

    def keys(self) -> list:
        with self._lock:
            return list(self._values)

    def get(self, key, build):
        with self._lock:
            if key in self._values:
                return self._values[key]
            key_lock = self._locks.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._values:
                    return self._values[key]
            value = build()
            with self._lock:
                self._values[key] = value
        return value


_VIEW_CACHE_ATTR = "_regtool_view_cache"
_VIEW_CACHE_LOCK = threading.Lock()


def view_cached(view, key, build):
    """``build()`` once per (PreparedView, key), kept on the view: what is derived from a view
    alone (crops, backbone features, the verifier's images), shared by every method that gets
    the same view object in one ``register`` call (cvsi and its pool) and, on a Reference's
    view, by every later query. Views never change once prepared. key: a hashable naming the
    value and every option it depends on. Thread-safe."""
    return view_cache(view).get(key, build)


def same_view(a: PreparedView, b: PreparedView) -> bool:
    """Whether two PreparedViews hold equal arrays and scalars (every field), so that whatever is
    derived from one (``view_cached``) holds for the other."""
    for field in fields(PreparedView):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if x is y:
            continue
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and np.array_equal(x, y)):
                return False
        elif x != y:
            return False
    return True


def view_cache(view) -> KeyedCache:
    """The KeyedCache kept on a PreparedView (made on first use)."""
    cache = view.__dict__.get(_VIEW_CACHE_ATTR)
    if cache is None:
        with _VIEW_CACHE_LOCK:
            cache = view.__dict__.setdefault(_VIEW_CACHE_ATTR, KeyedCache())
    return cache


def robust_extent(points: np.ndarray) -> tuple[float, np.ndarray]:
    """points (N, 3) -> (diagonal of the 2-98 percentile box in metres, (3,) median centre)."""
    lo, hi = np.percentile(points, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo)), np.median(points, axis=0)


def depth_edge_mask(depth_m: np.ndarray, threshold_rel: float) -> np.ndarray:
    """(H, W) bool: pixels whose depth differs from a 4-neighbour (valid or missing) by more than
    threshold_rel x their depth. These are object boundaries' flying pixels."""
    d = depth_m
    edge = np.zeros(d.shape, dtype=bool)
    for lo, hi, lo_edge, hi_edge in ((d[:-1], d[1:], edge[:-1], edge[1:]),
                                     (d[:, :-1], d[:, 1:], edge[:, :-1], edge[:, 1:])):
        ref = np.minimum(lo, hi)
        jump = (np.abs(hi - lo) > threshold_rel * np.maximum(ref, 1e-6)) | (ref <= 0)
        lo_edge |= jump
        hi_edge |= jump
    return edge


def _select(obs, depth_m: np.ndarray, options: PreprocessOptions) -> np.ndarray:
    import cv2

    mask = obs.mask & (depth_m > 0)
    if options.erosion_px > 0:
        k = 2 * options.erosion_px + 1
        eroded = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        if eroded.sum() >= MIN_POINTS:
            mask = eroded
    if options.edge_threshold_rel > 0 and mask.any():
        # a pixel's edge test reads its 4-neighbours only: the mask's box grown by one pixel suffices
        r0, r1, c0, c1 = mask_bounds(mask, grow=1)
        edge = np.zeros_like(mask)
        edge[r0:r1, c0:c1] = depth_edge_mask(depth_m[r0:r1, c0:c1], options.edge_threshold_rel)
        kept = mask & ~edge
        if kept.sum() >= MIN_POINTS:
            mask = kept
    return mask


def _view_from_selection(obs, depth_m: np.ndarray, select: np.ndarray) -> PreparedView:
    points, pixels = backproject(depth_m, obs.K, select)
    colors = None
    if obs.rgb is not None:
        colors = obs.rgb[pixels[:, 1].astype(int), pixels[:, 0].astype(int)].astype(np.float64) / 255.0
    extent, centre = robust_extent(points)
    return PreparedView(points=points, pixels=pixels, colors=colors, mask=select, rgb=obs.rgb,
                        K=obs.K, depth_m=depth_m, extent=extent, centre=centre)


def _gate(view: PreparedView, keep: np.ndarray) -> PreparedView:
    if keep.sum() < MIN_POINTS or keep.all():
        return view
    mask = np.zeros_like(view.mask)
    px = view.pixels[keep].astype(int)
    mask[px[:, 1], px[:, 0]] = True
    pts = view.points[keep]
    extent, centre = robust_extent(pts)
    return PreparedView(points=pts, pixels=view.pixels[keep],
                        colors=None if view.colors is None else view.colors[keep],
                        mask=mask, rgb=view.rgb, K=view.K, depth_m=view.depth_m,
                        extent=extent, centre=centre)


def _mask_core(view: PreparedView) -> np.ndarray:
    """(N,) bool: the points whose pixels lie deeper inside the mask than the median pixel.
    A dilated mask's outer ring holds the background; its core holds the object."""
    import cv2

    u, v = view.pixels[:, 0].astype(int), view.pixels[:, 1].astype(int)
    if len(u) == 0:
        return np.zeros(0, dtype=bool)
    # distances to the nearest pixel off the mask (the image border counts as off): the mask's box
    # with a one-pixel ring of zeros gives the same chamfer distances as the whole padded image
    r0, r1, c0, c1 = mask_bounds(view.mask)
    box = np.pad(view.mask[r0:r1, c0:c1], 1).astype(np.uint8)
    dist = cv2.distanceTransform(box, cv2.DIST_L2, 3)
    d = dist[v - r0 + 1, u - c0 + 1]
    return d >= np.median(d)


def prepare_view(obs, options: PreprocessOptions | None = None, ref_extent: float | None = None,
                 name: str = "query") -> PreparedView:
    """Observation -> PreparedView. ``ref_extent`` (metres) sets the gates' scale; None (for the
    reference itself) uses this view's own robust extent."""
    options = options or PreprocessOptions()
    depth_m = obs.depth_m
    view = _view_from_selection(obs, depth_m, _select(obs, depth_m, options))
    from regtool.scales import resolve_lengths

    scale = view.extent if ref_extent is None else ref_extent
    gates = resolve_lengths(options, scale, ("median_gate", "gate_radius"))[0]
    core = _mask_core(view)
    if gates["median_gate"] > 0:
        z = view.points[:, 2]
        view = _gate(view, np.abs(z - np.median(z[core])) < gates["median_gate"])
        core = _mask_core(view)
    if ref_extent is not None and options.gate_query_to_ref and gates["gate_radius"] > 0:
        dist = np.linalg.norm(view.points - np.median(view.points[core], axis=0), axis=1)
        view = _gate(view, dist < gates["gate_radius"])
    if len(view.points) < MIN_POINTS:
        raise InputError(f"{name}: only {len(view.points)} points left after preprocessing (need {MIN_POINTS})")
    if view.extent <= 0:
        raise InputError(f"{name}: the object's points are degenerate (zero extent)")
    return view


def prepare_pair(query, ref, options: PreprocessOptions | None = None) -> tuple[PreparedView, PreparedView]:
    """Preprocess the reference first, then the query with the reference's scale."""
    ref_view = prepare_view(ref, options, name="ref")
    query_view = prepare_view(query, options, ref_extent=ref_view.extent, name="query")
    return query_view, ref_view


def view_from_point_cloud(pcd, name: str) -> PreparedView:
    """An ``open3d.geometry.PointCloud`` (metres) -> PreparedView without image data."""
    points = np.asarray(pcd.points, dtype=np.float64)
    if points.ndim != 2 or len(points) < MIN_POINTS:
        raise InputError(f"{name}: point cloud has {len(points)} points; need at least {MIN_POINTS}")
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.all():
        raise InputError(f"{name}: point cloud contains NaN or inf coordinates")
    extent, centre = robust_extent(points)
    if extent <= 0:
        raise InputError(f"{name}: point cloud is degenerate (zero extent)")
    if extent > MAX_OBJECT_SPAN_M or extent < 1e-4:
        raise InputError(f"{name}: point cloud extent {extent:.3g} m; expected metres "
                         f"(an object 1e-4 to {MAX_OBJECT_SPAN_M:g} m wide)")
    colors = np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors() else None
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    return PreparedView(points=points, colors=colors, normals=normals, extent=extent, centre=centre)
