"""A reference view prepared once for many queries: ``regtool.prepare_reference``.

    ref = regtool.prepare_reference(ref_obs)       # cheap: nothing is computed yet
    res = regtool.register(query, ref)             # same result as register(query, ref_obs)
    results = regtool.register_many([q1, q2], ref) # later queries reuse the reference's work

A ``Reference`` holds the Observation (or open3d PointCloud) and caches, lazily, what backends
derive from the reference alone: the PreparedView per preprocessing option set, and on each
such view its own cache (``regtool.preprocess.view_cache``, the one ``view_cached`` fills with
crops, backbone maps and the verifier's images) keyed by (what, the options it depends on) ->
value: voxelised clouds with normals and FPFH (fpfh_ransac, fpfh_fgr, vfm_fpfh), backbone
features at the reference's points (vfm_fpfh), the PPF model's hash table (ppf, ppf_icp), the
CVSI model's reference encoding (cvsi). Each backend asks for its reference-side state with
``reference_cached(ref_view, key, build)``: on a view that belongs to a Reference it is built on
first use and reused, bit for bit; on any other view it is built each call. ``register(query,
observation)`` itself wraps the observation in a fresh Reference, so both paths run the same
code and give the same result.

Cached values are shared between queries: backends treat them as read-only (``register``
returns copies of the point arrays). The cache is thread-safe (pool members of ``cvsi`` run
on threads); a value whose build fails (BackendFailure) is not cached.
"""
from __future__ import annotations

import threading

from regtool.errors import InputError
from regtool.preprocess import view_cache

_REFERENCE_VIEW_ATTR = "_regtool_reference_view"   # marks a view that belongs to a Reference


class Reference:
    """One reference view (Observation or open3d PointCloud) with its lazily cached work.

    observation: what ``prepare_reference`` got. ``view(preprocess)`` -> the PreparedView
    for those preprocessing options (built once per option set). ``cache_keys()`` lists what
    has been cached so far (for inspection and tests).
    """

    def __init__(self, observation):
        from regtool.observation import Observation

        if isinstance(observation, Reference):
            raise InputError("ref: already a regtool.Reference")
        if not isinstance(observation, Observation) and not _is_point_cloud(observation):
            raise InputError(f"ref: expected a regtool.Observation or open3d PointCloud, "
                             f"got {type(observation).__name__}")
        self.observation = observation
        self._views: dict[str, object] = {}
        self._lock = threading.Lock()

    @property
    def is_point_cloud(self) -> bool:
        return _is_point_cloud(self.observation)

    def view(self, preprocess=None):
        """PreparedView of the reference for PreprocessOptions ``preprocess`` (None: defaults;
        a dict or PreprocessOptions); point-cloud references ignore preprocessing."""
        from regtool.preprocess import PreprocessOptions, prepare_view, view_from_point_cloud

        options = None if self.is_point_cloud else PreprocessOptions.from_any(preprocess)
        key = repr(options)
        with self._lock:
            view = self._views.get(key)
        if view is None:
            view = (view_from_point_cloud(self.observation, "ref") if options is None
                    else prepare_view(self.observation, options, name="ref"))
            setattr(view, _REFERENCE_VIEW_ATTR, True)
            with self._lock:
                view = self._views.setdefault(key, view)
        return view

    def cache_keys(self) -> list:
        """The (preprocess options, cache key) pairs built so far."""
        with self._lock:
            views = dict(self._views)
        return [(k, key) for k, v in views.items() for key in view_cache(v).keys()]

    def __repr__(self) -> str:
        kind = "PointCloud" if self.is_point_cloud else "Observation"
        return f"Reference({kind}, {len(self.cache_keys())} cached items)"


def reference_cached(view, key, build):
    """``build()`` once per (reference view, key) when ``view`` belongs to a Reference, else
    ``build()``. key: a hashable naming the value and every option it depends on; build: () ->
    the value, a deterministic function of the reference view and those options."""
    return view_cache(view).get(key, build) if is_cached_view(view) else build()


def is_cached_view(view) -> bool:
    """Whether ``view`` belongs to a Reference (its reference-side work is cached)."""
    return getattr(view, _REFERENCE_VIEW_ATTR, False)


def prepare_reference(ref) -> Reference:
    """A reference Observation (or open3d PointCloud) -> a ``Reference`` that caches, per
    backend, the work that depends on the reference alone. Nothing is computed until a
    ``register`` call needs it; pass it to ``register`` / ``register_many`` as ``ref``."""
    if isinstance(ref, Reference):
        return ref
    return Reference(ref)


def _is_point_cloud(x) -> bool:
    from regtool._o3d import o3d

    return isinstance(x, o3d.geometry.PointCloud)
