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
from pathlib import Path

import numpy as np

from regtool.errors import InputError
from regtool.preprocess import view_cache

_REFERENCE_VIEW_ATTR = "_regtool_reference_view"   # marks a view that belongs to a Reference


class Reference:
    """One reference view (Observation or open3d PointCloud) with its lazily cached work.

    observation: what ``prepare_reference`` got. ``view(preprocess)`` -> the PreparedView
    for those preprocessing options (built once per option set). ``cache_keys()`` lists what
    has been cached so far (for inspection and tests).
    """

    def __init__(self, observation, name: str = "ref"):
        """``name``: the reference's name in an InputError (``ref[k]`` in a ReferenceSet)."""
        from regtool.observation import Observation

        if isinstance(observation, Reference):
            raise InputError(f"{name}: already a regtool.Reference")
        if not isinstance(observation, Observation) and not _is_point_cloud(observation):
            raise InputError(f"{name}: expected a regtool.Observation or open3d PointCloud, "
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


SET_ORDERS = (None, "learned")     # ReferenceSet.order
# The set's defaults (docs/capturing_references.md#the-references-best-first-and-a-stop-on-the-sets-confidence):
# the references best first by their learned candidates, the rest skipped once the set verifier's
# probability of the best candidate reaches SET_STOP_ABOVE (no stop without a set verifier).
SET_ORDER = "learned"
SET_STOP_ABOVE = 0.6


class ReferenceSet:
    """Several references of ONE object, each with its object-to-camera pose in one common
    object frame (from a dataset's ground truth, a turntable, or chained registrations).

    references: [Reference]; poses: [(4, 4) float64 metres, T_obj_to_cam of reference k];
    stop_above: "default" (SET_STOP_ABOVE with a set verifier, else None), None (every reference
    proposes) or a probability in [0, 1]: the references not yet run are skipped (they still score
    the candidates) once the best candidate so far reaches it, by the set verifier's probability
    (without a set verifier, by its set score, the noisy-or). skip_far_deg: None, or an angle
    (deg): a reference not yet run is skipped when the best candidate so far (set score at least
    ``regtool.pipeline.reference_set.SKIP_FAR_MIN_SCORE``) puts the query camera more than this
    far round the object from that reference's camera (it would see the other side; it still
    scores the candidates). pool_references: None (each reference runs its method, pool and early
    stop as one reference would) or n >= 1: every reference proposes without its pool first, and
    the pool runs on the n references that believe the best candidate most, only when no
    candidate's set score reaches ``regtool.pipeline.reference_set.POOL_BELOW``. order: "default"
    (SET_ORDER), None (the references run in set order) or "learned": every reference's learned
    model runs first, and the references then run best first by their learned candidates' highest
    confidence score (with ``stop_above``, the ones surest of a candidate come before the stop;
    without it, the same result as in set order). skip_pools_above: None (each reference that
    runs decides its own pool, as one reference would) or a probability p: a reference that runs
    after one whose own learned pick reached p (``info["p_learned"]``, the probability a learned
    method's early stop reads) runs without its pool.
    set_verifier:
    "default" (the shipped ``regtool/weights/verifier_set.json``), a JSON path
    (``regtool.verify.set_scoring``) or None: which candidate wins and what the confidence is;
    None is the first release's rule (the highest noisy-or of the per-reference probabilities
    wins, and its confidence is the highest of them).
    ``register(query, reference_set)`` lets the references propose (best first, until the stop),
    scores every candidate against every reference and returns the query's object pose
    (``res.object_pose``) and the relative pose to the reference it is expressed against
    (``res.info["reference_index"]``).
    ``regtool.api.add_capture`` poses one more capture against the set and adds it when sure enough.
    """

    def __init__(self, references: list, poses: list, stop_above: float | str | None = "default",
                 skip_far_deg: float | None = None, pool_references: int | None = None,
                 set_verifier: str | None = "default", order: str | None = "default",
                 skip_pools_above: float | None = None):
        self.set_verifier = _set_verifier(set_verifier)
        if stop_above == "default":
            stop_above = SET_STOP_ABOVE if self.set_verifier is not None else None
        order = SET_ORDER if order == "default" else order
        if stop_above is not None and not (isinstance(stop_above, (int, float)) and 0.0 <= stop_above <= 1.0):
            raise InputError(f"stop_above: expected None or a probability in [0, 1], got {stop_above!r}")
        if skip_far_deg is not None and not (isinstance(skip_far_deg, (int, float)) and 0.0 < skip_far_deg <= 180.0):
            raise InputError(f"skip_far_deg: expected None or an angle in (0, 180] degrees, got {skip_far_deg!r}")
        if pool_references is not None and not (isinstance(pool_references, int) and not isinstance(pool_references, bool)
                                                and pool_references >= 1):
            raise InputError(f"pool_references: expected None or a number of references >= 1, got {pool_references!r}")
        if order not in SET_ORDERS:
            raise InputError(f"order: expected one of {SET_ORDERS}, got {order!r}")
        if skip_pools_above is not None and (isinstance(skip_pools_above, bool) or not (
                isinstance(skip_pools_above, (int, float)) and 0.0 <= skip_pools_above <= 1.0)):
            raise InputError(f"skip_pools_above: expected None or a probability in [0, 1], got {skip_pools_above!r}")
        if len(references) != len(poses):
            raise InputError(f"poses: expected one pose per reference ({len(references)}), got {len(poses)}")
        self.stop_above, self.skip_far_deg, self.pool_references = stop_above, skip_far_deg, pool_references
        self.order, self.skip_pools_above = order, skip_pools_above
        self.references, self.poses = [], []
        for k, (reference, pose) in enumerate(zip(references, poses)):
            self.add(reference, pose, name=f"poses[{k}]", ref_name=f"ref[{k}]")

    def __len__(self) -> int:
        return len(self.references)

    def add(self, observation, pose, name: str = "pose", ref_name: str = "ref") -> None:
        """Append a reference (an Observation of the same object, or its Reference) with its (4, 4)
        object-to-camera pose in the set's frame (``regtool.api.add_capture`` finds that pose by
        registration); ``name`` / ``ref_name``: the pose's and the reference's names in an InputError."""
        from regtool.geometry.se3 import check_transform

        reference = observation if isinstance(observation, Reference) else Reference(observation, ref_name)
        if reference.is_point_cloud:
            raise InputError(f"{ref_name}: a reference set takes RGB-D Observations (its candidates are "
                             "verified by render-and-compare), not point clouds")
        self.poses.append(check_transform(pose, name))
        self.references.append(reference)

    def __repr__(self) -> str:
        return f"ReferenceSet({len(self)} references)"


def prepare_reference(ref, poses=None, stop_above: float | str | None = "default", skip_far_deg: float | None = None,
                      pool_references: int | None = None, set_verifier: str | None = "default",
                      order: str | None = "default", skip_pools_above: float | None = None, **unknown):
    """A reference Observation (or open3d PointCloud) -> a ``Reference`` that caches, per
    backend, the work that depends on the reference alone. Nothing is computed until a
    ``register`` call needs it; pass it to ``register`` / ``register_many`` as ``ref``.

    Several references of one object: ``prepare_reference([r1, r2, ...], poses=[T1, T2, ...])``
    -> a ``ReferenceSet``; T_k (4, 4) metres is reference k's object-to-camera pose in one common
    object frame (for an object without a model, e.g. the first reference's camera frame:
    T_1 = identity); ``poses`` a list or a (K, 4, 4) array. One reference with ``poses=[T]``
    gives a set of one, whose results carry the query's object pose too. The set options
    (``ReferenceSet``): ``order`` (default "learned": the references run best first by their learned
    candidates; None: in set order), ``stop_above`` (default 0.6: skip the references not yet run
    once the set is that sure of its best candidate; None: every reference runs), ``skip_far_deg``
    (skip those the best candidate puts this far round the object from the query),
    ``pool_references`` (the pool runs on that many references, and only when the references'
    learned candidates leave the set unsure), ``skip_pools_above`` (the references after one
    this sure of its own learned pick run without their pools) and ``set_verifier`` (what picks
    the set's pose and gives its confidence; ``regtool.pipeline.reference_set``). Any other
    keyword is an InputError (an option of ``register``, such as ``method=``, belongs to that
    call)."""
    if unknown:
        raise InputError(f"prepare_reference: unknown option(s) {sorted(unknown)}; expected poses, stop_above, "
                         f"skip_far_deg, pool_references, set_verifier, order, skip_pools_above "
                         f"(register's options go to register)")
    for option, value in (("stop_above", None if stop_above == "default" else stop_above),
                          ("skip_far_deg", skip_far_deg), ("pool_references", pool_references),
                          ("order", None if order == "default" else order),
                          ("set_verifier", None if set_verifier == "default" else set_verifier),
                          ("skip_pools_above", skip_pools_above)):
        if value is not None and poses is None:
            raise InputError(f"{option}: an option of a reference set (give poses=[...])")
    if isinstance(poses, np.ndarray) and poses.ndim == 3:     # np.stack of the poses, (K, 4, 4)
        poses = list(poses)
    if isinstance(ref, ReferenceSet):
        if poses is not None:
            raise InputError("poses: the ReferenceSet already has its poses")
        return ref
    if isinstance(ref, (list, tuple)):
        if not ref:
            raise InputError("ref: expected at least one reference, got an empty list")
        if poses is None:
            if len(ref) == 1:
                return prepare_reference(ref[0])
            raise InputError("poses: several references need one object-to-camera pose each, in one common "
                             "object frame (poses=[T_obj_to_cam_1, ...])")
        if not isinstance(poses, (list, tuple)):
            raise InputError(f"poses: expected a list of (4, 4) poses or a (K, 4, 4) array, got {type(poses).__name__}")
        return ReferenceSet(list(ref), list(poses), stop_above, skip_far_deg, pool_references, set_verifier, order,
                            skip_pools_above)
    if poses is not None:
        if not isinstance(poses, (list, tuple)) or len(poses) != 1:
            raise InputError("poses: one reference takes a list of one pose, poses=[T_obj_to_cam]")
        return ReferenceSet([ref], list(poses), stop_above, skip_far_deg, pool_references, set_verifier, order,
                            skip_pools_above)
    if isinstance(ref, Reference):
        return ref
    return Reference(ref)


def _set_verifier(choice):
    """ReferenceSet's set_verifier, checked: None (the noisy-or pick, each reference's own
    probability as the confidence), "default" (the shipped one) or the path of an existing JSON
    file (read by ``regtool.verify.set_scoring`` when the set registers a query)."""
    if choice is None or choice == "default":
        return choice
    if not isinstance(choice, (str, Path)):
        raise InputError(f"set_verifier: expected None, \"default\" or a JSON path, got {type(choice).__name__}")
    if not Path(choice).expanduser().is_file():
        raise InputError(f"set_verifier: {str(choice)!r} does not exist")
    return str(choice)


def _is_point_cloud(x) -> bool:
    from regtool._o3d import o3d

    return isinstance(x, o3d.geometry.PointCloud)
