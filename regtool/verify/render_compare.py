"""Render-and-compare terms of candidate poses: each view's points seen by the other camera.

For a candidate T = T_ref_from_query and each direction (query points into the reference camera,
"q2r", with T; reference points into the query camera, "r2q", with T^-1), every sampled point is
moved, projected with the other camera's K (``u = fx x / z + cx``, pixel centres at integers,
as ``regtool.preprocess.backproject``) and compared with what that camera observed there:

  out_of_image   behind the camera or outside the image
  unknown        no valid depth observed near that pixel
  violation      in FRONT of the observed surface by more than tau: free space the camera saw
                 through, strong evidence against T
  occluded       BEHIND the observed surface by more than tau: hidden by something (allowed)
  consistent     within tau of the observed depth, on a pixel of the other view's mask
  outside_mask   within tau of the observed depth but on a pixel the mask rejects (a surface
                 that is not the object)

The observed depth of a pixel is the [min, max] of the valid depths in a (2r+1)^2 window, so a
point on an object's rim that lands a pixel off the silhouette is not called a violation.
tau = ``tau_rel`` x the REFERENCE extent (the scale of every tolerance in regtool). Each class is
a fraction of the direction's sampled points. Also per direction:

  tight          fraction of points within tau / 3 of the pixel's own depth, on the mask
  loose          fraction within LOOSE_FACTOR x tau of the window's depths, on the mask (how
                 nearly right a wrong pose is)
  silhouette     IoU, on a coarse grid of about 100 cells over the mask, of the cells hit by the
                 VISIBLE moved points (consistent, outside_mask or violation; occluded points do
                 not draw, so occluders are not punished) and the mask's cells
  sil_precision  fraction of the hit cells on the mask (a dilated mask does not lower it)
  colour         mean colour similarity exp(-|c_a - c_b|^2 / 2) of the consistent points, each
                 view's RGB normalised per channel by its mask's mean and std (lighting-robust);
                 0 where no point is consistent

  normal         mean cosine between each consistent point's surface normal, rotated into dst,
                 and the normal dst observed at its pixel (both from the depth images, facing
                 their camera; 0 where no point is consistent): a pose 10-30 deg off keeps its
                 points within tau of the surface but tilts their normals
  residual       mean |z - observed depth| / tau of the consistent points (1 where none): how
                 tightly the depths agree, continuous where ``tight`` is a count
  explained      fraction of the mask's coarse cells holding at least one consistent point: how
                 much of the observed object the pose explains, per region instead of on average
  facing         visible overlap: fraction of the points with a normal that land in the image, in
                 front of the camera, with their normal (rotated into dst) turned towards dst's
                 camera (cosine with the direction to the camera above FACING_MIN_COS; 0 where no
                 point has a normal): the share of src's surface the pose says dst could see. A
                 pose that turns the observed surface away from the other camera claims the views
                 share almost nothing, which the render-and-compare classes cannot tell from an
                 occluder (both are ``occluded``)
  self_occluded  fraction of the points that are occluded AND turned away from dst's camera: the
                 part of ``occluded`` the object hides from itself (the pose's claim that the
                 views see different sides), as opposed to a surface hidden by an occluder

and, from ``FitScorer`` (3-D nearest neighbours, no cameras, on FIT_MAX_POINTS points of each
view), fitness and coverage at tau.
Everything is vectorised over the K candidates; no ground truth anywhere.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np

from regtool._threads import map_with_helper
from regtool.errors import InputError
from regtool.geometry.camera import mask_bounds
from regtool.geometry.sampling import even_indices
from regtool.preprocess import view_cached
from regtool.verify.fit import FitScorer

TAU_REL = 0.03            # depth tolerance, x the reference extent
WINDOW_PX = 2             # half-size of the observed-depth window (pixels)
MASK_TOLERANCE_PX = 3     # the mask test uses the mask dilated by this many pixels
MAX_POINTS = 1000         # sampled points per view
FIT_MAX_POINTS = 256      # of them, for fitness and coverage (k-d tree queries dominate the cost)
SILHOUETTE_CELLS = 100    # about this many grid cells cover a mask
COLOUR_STD_FLOOR = 0.05   # of the [0, 1] RGB range, per channel
LOOSE_FACTOR = 4.0        # the "loose" term's tolerance, x tau
NORMAL_STRIDE_CELLS = 0.5  # normals from depth differences this many silhouette cells apart (at least 2 px)
NORMAL_MAX_JUMP_REL = 0.1  # a depth step over this x the depth between the differenced pixels: no normal
FACING_MIN_COS = 0.1      # a normal faces a camera where its cosine with the direction to it exceeds this
CHANNEL_OFFSETS = np.array([0, 256, 512])   # R, G, B rows of ViewImages' colour lookup table
# PoseVerifier.terms of this many poses or more: its three parts (fit and coverage, each
# direction's terms) shared between the calling thread and one helper (the same values)
TERMS_ON_TWO_THREADS = True
TERMS_ON_TWO_THREADS_FROM = 2

CLASSES = ("consistent", "outside_mask", "occluded", "violation", "unknown", "out_of_image")
EXTENDED_TERMS = ("normal", "residual", "explained", "facing", "self_occluded")   # only for a verifier that reads them
DIRECTION_TERMS = CLASSES + ("tight", "loose", "silhouette", "sil_precision", "colour") + EXTENDED_TERMS
DIRECTIONS = ("q2r", "r2q")
TERM_NAMES = tuple(f"{d}_{t}" for d in DIRECTIONS for t in DIRECTION_TERMS) + ("fitness", "coverage")
EXTENDED_TERM_NAMES = tuple(f"{d}_{t}" for d in DIRECTIONS for t in EXTENDED_TERMS)


class ViewImages:
    """What the verifier compares against in one view, computed once per view.

    depth (H, W) metres (0 missing); depth_lo / depth_hi (H, W): min / max valid depth in the
    window (inf / 0 where none); mask (H, W) bool dilated by MASK_TOLERANCE_PX; mask_cells (h, w)
    bool coarse silhouette, cell (px); rgb (H, W, 3) uint8 (None without RGB) with the mask's
    per-channel colour_mean / colour_std (``colour_at`` gives normalised colours); points (M, 3)
    sampled camera-frame points (m) with their normalised colours point_colour (M, 3) or None.
    Computed on first use: normals (H, W, 3) unit surface normals facing the camera (0 where none,
    ``depth_normals``) and the points' normals point_normal (M, 3) (0 where none).
    """

    def __init__(self, view, max_points: int = MAX_POINTS, name: str = "view"):
        import cv2

        for field in ("depth_m", "K", "mask", "pixels"):
            if getattr(view, field) is None:
                raise InputError(f"{name}.{field}: the verifier needs RGB-D views (got a point cloud)")
        depth = np.nan_to_num(np.asarray(view.depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        depth[depth < 0] = 0.0
        self.depth, self.K = depth, np.asarray(view.K, dtype=np.float64)
        self.H, self.W = depth.shape
        kernel = np.ones((2 * WINDOW_PX + 1, 2 * WINDOW_PX + 1), np.uint8)
        valid = depth > 0
        self.depth_lo = cv2.erode(np.where(valid, depth, np.float32(np.inf)), kernel,
                                  borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
        self.depth_hi = cv2.dilate(depth, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
        mask = np.asarray(view.mask, dtype=bool)
        k = 2 * MASK_TOLERANCE_PX + 1
        self.mask = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        area = max(int(mask.sum()), 1)
        self.cell = max(2, int(round(np.sqrt(area / SILHOUETTE_CELLS))))
        self.cells_w, self.cells_h = -(-self.W // self.cell), -(-self.H // self.cell)
        self.mask_cells = self._cells_of_mask(mask)
        idx = even_indices(len(view.points), max_points)
        self.points = np.asarray(view.points, dtype=np.float64)[idx]
        self.point_pixels = np.rint(np.asarray(view.pixels, dtype=np.float64)[idx]).astype(np.int64)   # (M, 2) u, v
        self.rgb, self.point_colour = None, None
        if view.rgb is not None and view.colors is not None:
            self.rgb = np.asarray(view.rgb)
            on_mask = self.rgb[mask].astype(np.float32) / 255.0
            self.colour_mean = on_mask.mean(axis=0)
            self.colour_std = np.maximum(on_mask.std(axis=0), COLOUR_STD_FLOOR)
            self.point_colour = (np.asarray(view.colors, dtype=np.float32)[idx] - self.colour_mean) / self.colour_std
            # every channel value's normalised colour, the same float32 expression as per pixel:
            # a lookup instead of normalising each gathered pixel (the same values, bit for bit)
            self._colour_table = ((np.arange(256, dtype=np.float32)[:, None] / 255.0 - self.colour_mean)
                                  / self.colour_std).T.ravel()

    @cached_property
    def point_normal(self) -> np.ndarray:
        """(M, 3) the normals at the sampled points' pixels."""
        u = np.clip(self.point_pixels[:, 0], 0, self.W - 1)
        v = np.clip(self.point_pixels[:, 1], 0, self.H - 1)
        return self.normals[v, u]

    @cached_property
    def normals(self) -> np.ndarray:
        """(H, W, 3) ``depth_normals`` inside the dilated mask's bounding box (0 elsewhere): only
        points on the mask are consistent, so only there are normals compared."""
        stride = max(2, int(round(NORMAL_STRIDE_CELLS * self.cell)))
        out = np.zeros((self.H, self.W, 3), np.float32)
        bounds = mask_bounds(self.mask, grow=stride)
        if bounds is None:
            return out
        v0, v1, u0, u1 = bounds
        K = self.K.copy()
        K[0, 2] -= u0
        K[1, 2] -= v0
        out[v0:v1, u0:u1] = depth_normals(self.depth[v0:v1, u0:u1], K, stride)
        return out

    def colour_at(self, vi: np.ndarray, ui: np.ndarray) -> np.ndarray:
        """Normalised RGB (..., 3) float32 observed at pixels (vi, ui) (row, column arrays)."""
        return self.colour_at_flat(np.asarray(vi, dtype=np.int64) * self.W + ui)

    def colour_at_flat(self, flat: np.ndarray) -> np.ndarray:
        """Normalised RGB (..., 3) float32 at flat pixel indices ``v * W + u``."""
        values = np.take(self.rgb.reshape(-1, 3), flat, axis=0).astype(np.intp)
        values += CHANNEL_OFFSETS
        return np.take(self._colour_table, values)

    def at(self, image: np.ndarray, flat: np.ndarray) -> np.ndarray:
        """One of this view's (H, W) or (H, W, C) images at flat pixel indices ``v * W + u`` (...,)
        -> (...) or (..., C): ``image[v, u]``, gathered from the flattened image (faster)."""
        if image.ndim == 2:
            return np.take(image.reshape(-1), flat)
        return np.take(image.reshape(-1, image.shape[2]), flat, axis=0)

    def _cells_of_mask(self, mask: np.ndarray) -> np.ndarray:
        """(H, W) bool -> (h, w) bool: cells at least half covered by the mask."""
        padded = np.zeros((self.cells_h * self.cell, self.cells_w * self.cell), np.float32)
        padded[:self.H, :self.W] = mask
        blocks = padded.reshape(self.cells_h, self.cell, self.cells_w, self.cell)
        return blocks.mean(axis=(1, 3)) >= 0.5


def depth_normals(depth: np.ndarray, K: np.ndarray, stride: int) -> np.ndarray:
    """depth (H, W) metres (0 missing), K (3, 3), stride (px) -> (H, W, 3) float32 unit normals,
    camera frame, facing the camera: the cross product of the back-projected points' central
    differences ``stride`` pixels either side along the rows and the columns. 0 where a pixel or
    one of its four neighbours has no depth or the depth steps by more than NORMAL_MAX_JUMP_REL x
    the depth (an occluding edge)."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    z = depth.astype(np.float32)
    P = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=2)
    out = np.zeros((H, W, 3), np.float32)
    s = int(stride)
    if H <= 2 * s or W <= 2 * s:
        return out
    du = P[s:-s, 2 * s:] - P[s:-s, :-2 * s]
    dv = P[2 * s:, s:-s] - P[:-2 * s, s:-s]
    n = np.cross(du, dv)
    zc = z[s:-s, s:-s]
    limit = NORMAL_MAX_JUMP_REL * zc
    ok = ((zc > 0) & (z[s:-s, 2 * s:] > 0) & (z[s:-s, :-2 * s] > 0) & (z[2 * s:, s:-s] > 0) & (z[:-2 * s, s:-s] > 0)
          & (np.abs(du[..., 2]) < limit) & (np.abs(dv[..., 2]) < limit))
    norm = np.linalg.norm(n, axis=2)
    ok &= norm > 0
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-12)[..., None], 0.0)
    facing = (n * P[s:-s, s:-s]).sum(axis=2) > 0          # pointing away from the camera: flip
    out[s:-s, s:-s] = np.where(facing[..., None], -n, n)
    return out


def direction_terms(src: ViewImages, dst: ViewImages, Ts_dst_from_src: np.ndarray, tau: float,
                    extended: bool = True) -> dict:
    """src's sampled points moved by each of Ts (K, 4, 4) into dst's camera and compared with
    dst's observation -> {term: (K,) float64} for the terms of DIRECTION_TERMS (module docstring);
    without EXTENDED_TERMS unless ``extended``."""
    Ts = np.asarray(Ts_dst_from_src, dtype=np.float64)
    n_cand, n_pts = len(Ts), len(src.points)
    if n_pts == 0:
        return {t: np.zeros(n_cand) for t in DIRECTION_TERMS if extended or t not in EXTENDED_TERMS}
    X = src.points[None] @ np.transpose(Ts[:, :3, :3], (0, 2, 1)) + Ts[:, None, :3, 3]   # (K, N, 3)
    z = X[..., 2]
    in_front = z > 1e-6
    z_safe = np.where(in_front, z, 1.0)
    u = np.rint(dst.K[0, 0] * X[..., 0] / z_safe + dst.K[0, 2])
    v = np.rint(dst.K[1, 1] * X[..., 1] / z_safe + dst.K[1, 2])
    inside = in_front & (u >= 0) & (u < dst.W) & (v >= 0) & (v < dst.H)
    ui = np.where(inside, u, 0).astype(np.int64)
    vi = np.where(inside, v, 0).astype(np.int64)
    flat = vi * dst.W + ui
    lo, hi, centre = dst.at(dst.depth_lo, flat), dst.at(dst.depth_hi, flat), dst.at(dst.depth, flat)
    on_mask = dst.at(dst.mask, flat)
    known = inside & (hi > 0)
    violation = known & (z < lo - tau)
    occluded = known & ~violation & (z > hi + tau)
    agrees = known & ~violation & ~occluded
    consistent = agrees & on_mask
    outside_mask = agrees & ~on_mask
    tight = consistent & (centre > 0) & (np.abs(z - centre) < tau / 3)
    loose = known & on_mask & (z >= lo - LOOSE_FACTOR * tau) & (z <= hi + LOOSE_FACTOR * tau)
    fraction = lambda b: b.mean(axis=1)   # noqa: E731
    terms = {"consistent": fraction(consistent), "outside_mask": fraction(outside_mask),
             "occluded": fraction(occluded), "violation": fraction(violation),
             "unknown": fraction(inside & ~known), "out_of_image": fraction(~inside),
             "tight": fraction(tight), "loose": fraction(loose)}
    terms.update(_silhouette_terms(dst, ui, vi, agrees | violation))
    terms["colour"] = _colour_terms(src, dst, flat, consistent)
    if extended:
        terms.update(_extended_terms(src, dst, Ts, X, ui, vi, flat, centre, inside, consistent, occluded, tau))
    return terms


def _extended_terms(src: ViewImages, dst: ViewImages, Ts, X, ui, vi, flat, centre, inside, consistent, occluded,
                    tau: float) -> dict:
    """(K, N, 3) moved points, (K, N) pixels and their flat indices, observed centre depths and
    inside / consistent / occluded flags -> {normal, residual, explained, facing, self_occluded}
    (K,) (module docstring)."""
    terms = {}
    z = X[..., 2]
    normals = np.einsum("kij,nj->kni", Ts[:, :3, :3], src.point_normal)        # (K, N, 3)
    cosine = (normals * dst.at(dst.normals, flat)).sum(axis=2)
    with_normal = consistent & (np.abs(cosine) > 0)
    terms["normal"] = np.where(with_normal.any(axis=1), (cosine * with_normal).sum(axis=1)
                               / np.maximum(with_normal.sum(axis=1), 1), 0.0)
    measured = consistent & (centre > 0)
    residual = np.minimum(np.abs(z - centre) / tau, 1.0) * measured
    n_measured = measured.sum(axis=1)
    terms["residual"] = np.where(n_measured > 0, residual.sum(axis=1) / np.maximum(n_measured, 1), 1.0)
    terms["explained"] = _explained_cells(dst, ui, vi, consistent)
    terms.update(_facing_terms(src, X, normals, inside, occluded))
    return terms


def _facing_terms(src: ViewImages, X: np.ndarray, normals: np.ndarray, inside: np.ndarray,
                  occluded: np.ndarray) -> dict:
    """X (K, N, 3) src's points moved into dst's camera (m), normals (K, N, 3) their normals moved
    the same way (0 where none), inside / occluded (K, N) -> {facing, self_occluded} (K,)."""
    has_normal = np.abs(src.point_normal).sum(axis=1) > 0                       # (N,)
    to_camera = -X / np.maximum(np.linalg.norm(X, axis=2, keepdims=True), 1e-12)
    cosine = (normals * to_camera).sum(axis=2)                                  # (K, N)
    facing = inside & has_normal & (cosine > FACING_MIN_COS)
    turned_away = has_normal & (cosine <= FACING_MIN_COS)
    n_with = int(has_normal.sum())
    return {"facing": facing.sum(axis=1) / max(n_with, 1) if n_with else np.zeros(len(X)),
            "self_occluded": (occluded & turned_away).mean(axis=1)}


def _cells_hit(dst: ViewImages, ui: np.ndarray, vi: np.ndarray, points: np.ndarray) -> np.ndarray:
    """ui, vi (K, N) pixels, points (K, N) bool -> (K, h * w) bool: the coarse cells of dst that
    hold at least one of each candidate's selected points."""
    n_cand, n_cells = len(ui), dst.cells_h * dst.cells_w
    cell = (vi // dst.cell) * dst.cells_w + ui // dst.cell + np.arange(n_cand)[:, None] * n_cells
    return np.bincount(cell[points], minlength=n_cand * n_cells).reshape(n_cand, n_cells) > 0


def _silhouette_terms(dst: ViewImages, ui: np.ndarray, vi: np.ndarray, visible: np.ndarray) -> dict:
    """ui, vi (K, N) pixels, visible (K, N) bool -> {"silhouette": IoU, "sil_precision"} (K,)."""
    hit = _cells_hit(dst, ui, vi, visible)
    mask = dst.mask_cells.reshape(-1)
    both = (hit & mask).sum(axis=1)
    union = (hit | mask).sum(axis=1)
    n_hit = hit.sum(axis=1)
    return {"silhouette": both / np.maximum(union, 1), "sil_precision": both / np.maximum(n_hit, 1)}


def _explained_cells(dst: ViewImages, ui: np.ndarray, vi: np.ndarray, consistent: np.ndarray) -> np.ndarray:
    """(K,) fraction of dst's mask cells that hold at least one of the (K, N) consistent points."""
    mask = dst.mask_cells.reshape(-1)
    return (_cells_hit(dst, ui, vi, consistent) & mask).sum(axis=1) / max(int(mask.sum()), 1)


def _colour_terms(src: ViewImages, dst: ViewImages, flat: np.ndarray, consistent: np.ndarray) -> np.ndarray:
    """flat (K, N) pixel indices -> (K,) mean colour similarity over the consistent points (0 where
    none or without RGB)."""
    if src.point_colour is None or dst.rgb is None:
        return np.zeros(len(flat))
    diff = dst.colour_at_flat(flat) - src.point_colour[None]                 # (K, N, 3)
    similarity = np.exp(-0.5 * (diff * diff).sum(axis=2))
    n = consistent.sum(axis=1)
    return np.where(n > 0, (similarity * consistent).sum(axis=1) / np.maximum(n, 1), 0.0)


class PoseVerifier:
    """Scores many candidate poses of one pair by render-and-compare (module docstring).

    verifier = PoseVerifier(query_view, ref_view)       # PreparedViews with depth, K, mask
    terms = verifier.terms(Ts)                          # Ts (K, 4, 4) T_ref_from_query
                                                        # -> {name: (K,)} for TERM_NAMES
    Views without images (point-cloud input) get only fitness and coverage (``geometric_only``);
    ``extended=False`` leaves out EXTENDED_TERM_NAMES (what a verifier that does not read them
    need not pay for).
    """

    def __init__(self, query_view, ref_view, tau_rel: float = TAU_REL, max_points: int = MAX_POINTS,
                 extended: bool = True):
        self.extended = bool(extended)
        if not 0 < tau_rel < 1:
            raise InputError(f"tau_rel: expected a fraction in (0, 1), got {tau_rel}")
        self.tau = float(tau_rel * ref_view.extent)
        self.fit = FitScorer(query_view, ref_view, self.tau, max_points=min(max_points, FIT_MAX_POINTS))
        self.geometric_only = any(getattr(v, f) is None for v in (query_view, ref_view)
                                  for f in ("depth_m", "K", "mask", "pixels"))
        if not self.geometric_only:
            self.query = view_cached(query_view, ("verifier_images", max_points),
                                     lambda: ViewImages(query_view, max_points, "query"))
            self.ref = view_cached(ref_view, ("verifier_images", max_points), lambda: ViewImages(ref_view, max_points, "ref"))

    @classmethod
    def of_pair(cls, query_view, ref_view, tau_rel: float = TAU_REL, max_points: int = MAX_POINTS,
                extended: bool = True) -> "PoseVerifier":
        """The verifier of this pair of PreparedViews, built once and kept on the query view: a later
        call with the same two view objects and settings (cvsi's selection, then ``register``'s
        verification of the returned pose) reuses it. Each view's images are kept on the view
        itself, so a ``regtool.Reference``'s view builds its own once for every query."""
        key = ("verifier_pair", id(ref_view), float(tau_rel), int(max_points), bool(extended))
        kept_ref, verifier = view_cached(query_view, key,
                                         lambda: (ref_view, cls(query_view, ref_view, tau_rel, max_points, extended)))
        if kept_ref is not ref_view:     # an id reused by a newer object: build, uncached
            return cls(query_view, ref_view, tau_rel, max_points, extended)
        return verifier

    def terms(self, Ts: np.ndarray) -> dict:
        """Ts (K, 4, 4) T_ref_from_query -> {term: (K,) float64}."""
        Ts = np.asarray(Ts, dtype=np.float64)
        if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
            raise InputError(f"poses: expected (K, 4, 4) transforms, got shape {Ts.shape}")
        if not np.all(np.isfinite(Ts)):
            raise InputError("poses: contain NaN or inf")
        def fit_terms():
            return {"fitness": self.fit.fitness_many(Ts), "coverage": self.fit.coverage_many(Ts)}

        if self.geometric_only:
            return fit_terms()
        Ts_inv = invert_many(Ts)
        jobs = [fit_terms,
                lambda: {f"q2r_{k}": v for k, v in direction_terms(self.query, self.ref, Ts, self.tau,
                                                                   self.extended).items()},
                lambda: {f"r2q_{k}": v for k, v in direction_terms(self.ref, self.query, Ts_inv, self.tau,
                                                                   self.extended).items()}]
        if TERMS_ON_TWO_THREADS and len(Ts) >= TERMS_ON_TWO_THREADS_FROM:
            parts = map_with_helper(lambda job: job(), jobs, "regtool-terms")
        else:
            parts = [job() for job in jobs]
        out = {k: v for part in parts for k, v in part.items()}
        return {k: out[k] for k in TERM_NAMES if k in out}


def invert_many(Ts: np.ndarray) -> np.ndarray:
    """(K, 4, 4) rigid transforms -> (K, 4, 4) their inverses [R^T, -R^T t]."""
    R_t = np.transpose(Ts[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(Ts)
    out[:, :3, :3] = R_t
    out[:, :3, 3] = -np.einsum("kij,kj->ki", R_t, Ts[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out
