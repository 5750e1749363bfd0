"""The public registration API: register(), methods(), absolute_pose(); add_capture() for reference sets."""
from __future__ import annotations

import numbers
from time import perf_counter

import numpy as np

from regtool.backends.named_weights import named_verifier
from regtool.backends.registry import available_backends, get_backend, get_backend_class
from regtool.errors import InputError
from regtool.geometry.se3 import check_transform, invert_transform
from regtool.observation import Observation
from regtool.pipeline.reference_set import register_with_set
from regtool.pipeline.run import finish_result, learned_rank, recipe_for, run_list, run_method
from regtool.pipeline.selection import SelectionStage, Verification
from regtool.preprocess import (
    PreprocessOptions,
    prepare_view,
    same_view,
    view_from_point_cloud,
)
from regtool.reference import Reference, ReferenceSet, prepare_reference
from regtool.refine import REFINE_METHODS, RefineOptions
from regtool.result import RegistrationResult

VERIFICATION_OPTIONS = ("verifier", "score_rel", "score")   # register options of every method


def methods() -> list[str]:
    """Names of the registered backends."""
    return available_backends()


# A reference set's query views that come out equal are one view (see register's stage_for).
# False: one per reference (the same poses; for timing only).
SHARE_QUERY_VIEWS = True


def _is_point_cloud(x) -> bool:
    from regtool._o3d import o3d

    return isinstance(x, o3d.geometry.PointCloud)


MAX_SEED = 2**31 - 1     # Open3D's random seed is a C int


def _prepare(query, ref, needs_image: bool, method: str, preprocess):
    """-> (query PreparedView, reference PreparedView). ``ref`` may be a regtool.Reference; an
    Observation or PointCloud is wrapped in a fresh one, so both run the same code."""
    reference = ref if isinstance(ref, Reference) else None
    if reference is not None:
        ref = reference.observation
    if _is_point_cloud(query) or _is_point_cloud(ref):
        if not (_is_point_cloud(query) and _is_point_cloud(ref)):
            raise InputError("query/ref: pass two Observations or two open3d PointClouds, not a mix")
        if needs_image:
            raise InputError(f"query: method {method!r} needs RGB-D Observations, not point clouds")
        return view_from_point_cloud(query, "query"), (reference or Reference(ref)).view()
    for name, obs in (("query", query), ("ref", ref)):
        if not isinstance(obs, Observation):
            raise InputError(f"{name}: expected a regtool.Observation or open3d PointCloud, got {type(obs).__name__}")
        if needs_image and obs.rgb is None:
            raise InputError(f"{name}.rgb: method {method!r} needs an RGB image (rgb is None)")
    options = PreprocessOptions.from_any(preprocess)
    ref_view = (reference or Reference(ref)).view(options)     # the reference first, as prepare_pair
    return prepare_view(query, options, ref_extent=ref_view.extent, name="query"), ref_view


def _preprocess_defaults(classes) -> dict | None:
    """A backend may bring its own preprocessing defaults (open3d_reference: none at all); several
    methods share one preparation, so theirs apply only when they all agree (else regtool's)."""
    defaults = [getattr(cls, "preprocess_defaults", None) for cls in classes]
    return defaults[0] if all(d == defaults[0] for d in defaults) else None


def _setup_call(method, refine, threshold, preprocess, refine_options, options: dict):
    """register's method, refinement, threshold and backend options checked (InputError) and its
    backends built, before any view is read: options loses the verification options ->
    (method names, {name: backend} with the pool members, their classes, the Verification,
    the preprocessing options (a method's own defaults where none are given), seconds loading)."""
    if refine is not None and refine not in REFINE_METHODS:
        raise InputError(f"refine: expected None or one of {list(REFINE_METHODS)}, got {refine!r}")
    if refine_options is not None and not isinstance(refine_options, dict):
        raise InputError(f"refine_options: expected a dict of RefineOptions fields, got {type(refine_options).__name__}")
    if refine_options and refine is None:
        raise InputError("refine_options: given without refine=; name the refinement too")
    if refine_options:
        try:
            RefineOptions(**{k: v for k, v in refine_options.items() if k != "verify"})
        except TypeError as exc:
            raise InputError(f"refine_options: {exc}") from exc
    names = _method_names(method)
    verification_options = {k: options.pop(k) for k in VERIFICATION_OPTIONS if k in options}
    per_method_options = _split_options(names, options)
    t0 = perf_counter()
    backends = {name: get_backend(name, per_method_options[name]) for name in names}
    for name in names:
        for member in recipe_for(backends[name]).pool:     # pool members load once, with their defaults
            backends.setdefault(member, get_backend(member, {}))
    verification = _verification(verification_options, [backends[n] for n in names])
    t_load = perf_counter() - t0
    classes = [get_backend_class(name) for name in names]
    if preprocess is None:
        preprocess = _preprocess_defaults(classes)
    if threshold is not None and not (isinstance(threshold, numbers.Real) and np.isfinite(threshold) and threshold > 0):
        raise InputError(f"threshold: expected a positive distance in metres, got {threshold!r}")
    return names, backends, classes, verification, preprocess, t_load


def check_register_options(method="cvsi", refine: str | None = None, threshold: float | None = None,
                           preprocess=None, refine_options: dict | None = None, **options) -> None:
    """InputError where ``register(query, ref, method, refine, ..., **options)`` would raise one
    for its options whatever the views: what register checks before it reads a view, the
    preprocessing options and the verifier's file. For callers that run many registrations (the
    benchmark), so that a misspelt option fails at once rather than on every pair."""
    *_, verification, preprocess, _ = _setup_call(method, refine, threshold, preprocess, refine_options, dict(options))
    PreprocessOptions.from_any(preprocess)
    verification.load()


def register(query, ref, method="cvsi", refine: str | None = None, seed: int = 0,
             threshold: float | None = None, preprocess=None, refine_options: dict | None = None,
             **options) -> RegistrationResult:
    """Estimate T_ref_from_query: the (4, 4) transform mapping QUERY camera points into the
    REFERENCE camera frame (``P_ref = P_query @ R.T + t``).

    query, ref: Observations (or open3d PointClouds for geometry-only methods), each with the
    object's mask; ``ref`` may be a ``regtool.Reference`` (``prepare_reference``: the reference's
    work is cached for later queries, same result) or a ReferenceSet (``prepare_reference([r1, r2,
    ...], poses=[T1, T2, ...])``: several references of one object with their object-to-camera
    poses; the references propose best first until the set is sure (``ReferenceSet``), every
    candidate is scored against every reference, and
    ``res.object_pose`` is the query's object pose in the set's frame, ``res.transformation``
    relative to reference ``res.info["reference_index"]``; see ``regtool.pipeline.reference_set``).
    method: one of ``methods()``, or a list of them: each proposes its pose, the best 5 distinct
    are refined and the verifier's best wins (``res.method`` names it; ``res.info["candidates"]`` holds every member's score). refine: None
    or one of ``regtool.refine.REFINE_METHODS``: "icp" (point-to-point, also named
    "point_to_point"), "point_to_plane", "colored_icp", "gicp", applied to the pick, kept where the
    verifier scores it at least as high (``refine_options={"verify": False}``: always kept). seed:
    an integer from 0 to 2**31 - 1; same inputs and seed give the same result (to floating-point
    precision for the methods that end in ICP), except for ``open3d_reference`` and
    ``open3d_reference_icp``, the plain Open3D yardstick, which are not deterministic.
    threshold: inlier distance (m) for fitness/inlier_rmse, default 0.02 x the reference extent.
    preprocess: dict of PreprocessOptions. refine_options: dict of ``regtool.refine.RefineOptions``
    for ``refine`` (e.g. metric ICP levels ``{"levels_m": [(0.05, 0.1), (0.025, 0.025)]}`` for scenes).
    verifier (a verifier JSON; None: the shipped one, or a cvsi weights name's own), score_rel
    (the verifier's depth tolerance x the reference extent, default 0.03) and score (the same in
    metres): how every method's candidates, refinement and result are verified. Other keyword
    options go to the backend(s) and are validated by them (with a list of methods:
    ``{method_name: {option: value}}`` per method).

    Every result is verified by render-and-compare (``regtool.verify``): ``res.confidence`` is the
    calibrated probability that MSSD < 0.1 x diameter, given the pick's rivals where there were
    any. Point-cloud inputs have no images to compare with: their confidence is the backend's own.
    ``res.info`` keys, besides the backend's own: verification (the returned pose's terms),
    backend_confidence, fitness_threshold, ref_extent; refine (with refine=: ICP levels, kept,
    verifier_scores); after a selection among candidates: selected, selection_candidates,
    selection_poses, selection_scores, consensus, candidate_refine; cvsi with a pool: pool_run,
    p_learned (and a pool member's pick: its info prefixed pool_, T_learned); a method list:
    candidates; a failed backend: failure.
    """
    t_start = perf_counter()
    if isinstance(ref, (list, tuple)):
        raise InputError("ref: several references go through regtool.prepare_reference(refs, poses=[...]) first")
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise InputError(f"seed: expected an integer from 0 to {MAX_SEED} (2**31 - 1), got {seed!r}")
    names, backends, classes, verification, preprocess, t_load = _setup_call(
        method, refine, threshold, preprocess, refine_options, options)   # t_load: imports, model loading, warm-up
    needs_image = any(cls.needs_image for cls in classes)
    method_label = names[0] if len(names) == 1 else str(names)

    query_views = []    # the query's views prepared in this call, one per reference of a set

    def stage_for(reference):
        """-> (the SelectionStage of the query against one reference, the preparation's seconds).
        A query view equal to one prepared for an earlier reference of the set is that view, so
        what is derived from it (its crop, backbone features, verifier images) is computed once."""
        t0 = perf_counter()
        query_view, ref_view = _prepare(query, reference, needs_image, method_label, preprocess)
        earlier = next((v for v in query_views if same_view(v, query_view)), None) if SHARE_QUERY_VIEWS else None
        if earlier is None:
            query_views.append(query_view)
        else:
            query_view = earlier
        t_pre = perf_counter() - t0
        return SelectionStage(query_view, ref_view, verification), t_pre

    def run_on(stage, t_pre, with_pool: bool = True):
        """-> the RegistrationResult of the method(s) on one stage's pair of views (a learned
        method without its pool when not ``with_pool``)."""
        q_view, r_view = stage.query_view, stage.ref_view
        runs = [run_method(name, backends[name], backends, stage, q_view, r_view, int(seed), with_pool)
                for name in names]
        run = runs[0] if len(runs) == 1 else run_list(names, runs, stage)
        return finish_result(run, stage, q_view, r_view, threshold, refine, refine_options, {"preprocess": t_pre})

    def rank_on(stage) -> float | None:
        """The first method's learned candidates on one stage -> their best confidence score (None: none)."""
        return learned_rank(names[0], backends[names[0]], stage, stage.query_view, stage.ref_view, int(seed))

    if isinstance(ref, ReferenceSet):
        result = register_with_set(ref, stage_for, run_on, refine, refine_options, rank_on)
    else:
        result = run_on(*stage_for(ref))
    result.timings["total"] = perf_counter() - t_start - t_load
    result.timings["load"] = t_load
    return result


def register_many(queries, ref, **kwargs) -> list:
    """Register each query of ``queries`` (a sequence of Observations, or of open3d PointClouds
    for geometry-only methods) against ONE reference -> list of RegistrationResult, in order.
    ``ref``: a Reference or what ``prepare_reference`` accepts (prepared once here). kwargs:
    as ``register`` (method, refine, seed, threshold, preprocess, backend options).
    Each result equals ``register(query, ref, **kwargs)``; the reference's work is done once."""
    if isinstance(queries, (str, bytes)) or not hasattr(queries, "__iter__"):
        raise InputError(f"queries: expected a list of Observations, got {type(queries).__name__}")
    reference = prepare_reference(ref)
    return [register(query, reference, **kwargs) for query in queries]


def add_capture(reference_set: ReferenceSet, observation, min_confidence: float = 0.5, **register_options):
    """Pose ``observation`` (one more capture of the set's object, with its mask) against the
    ReferenceSet and add it, with the pose found, where ``res.confidence >= min_confidence``: a
    set built from captures without ground truth. -> the RegistrationResult; ``res.info["added"]``
    says whether the capture joined the set, ``res.object_pose`` is its pose. register_options:
    as ``register``."""
    if not isinstance(reference_set, ReferenceSet):
        raise InputError(f"reference_set: expected a ReferenceSet (prepare_reference(refs, poses=...)), "
                         f"got {type(reference_set).__name__}")
    if not (isinstance(min_confidence, numbers.Real) and 0.0 <= min_confidence <= 1.0):
        raise InputError(f"min_confidence: expected a probability in [0, 1], got {min_confidence!r}")
    result = register(observation, reference_set, **register_options)
    added = result.object_pose is not None and result.confidence >= min_confidence
    if added:
        reference_set.add(observation, result.object_pose)
    result.info["added"] = bool(added)
    return result


def _verification(options: dict, backends: list) -> Verification:
    """register's verifier / score_rel / score -> the Verification of every method; without a
    verifier, a cvsi weights name's own (auto: its calibration), else the shipped one."""
    options = dict(options)
    if options.get("verifier") is None:
        for backend in backends:
            if backend.name == "auto" and backend.options.calibration is not None:
                options["verifier"] = backend.options.calibration
                break
            weights = getattr(getattr(backend, "options", None), "weights", None)
            if backend.name in ("cvsi", "auto") and named_verifier(weights) is not None:
                options["verifier"] = named_verifier(weights)
                break
    try:
        return Verification(**options)
    except TypeError as exc:
        raise InputError(f"verification options: {exc}") from exc


def _method_names(method) -> list[str]:
    """method: a name or a non-empty list/tuple of distinct names -> list of names."""
    if isinstance(method, str):
        return [method]
    if isinstance(method, (list, tuple)) and method and all(isinstance(m, str) for m in method) \
            and len(set(method)) == len(method):
        return list(method)
    raise InputError(f"method: expected a method name or a list of distinct names from {methods()}, got {method!r}")


def _split_options(names: list[str], options: dict) -> dict:
    """Backend options for one method as they come; for several, {name: {option: value}}."""
    if len(names) == 1:
        return {names[0]: options}
    unknown = set(options) - set(names)
    if unknown:
        raise InputError(f"options: with several methods, pass {{method: {{option: value}}}} for methods "
                         f"among {names}; got {sorted(unknown)}")
    for name, opts in options.items():
        if not isinstance(opts, dict):
            raise InputError(f"options[{name!r}]: expected a dict of backend options, got {type(opts).__name__}")
    return {name: dict(options.get(name, {})) for name in names}


def absolute_pose(result, ref_pose) -> np.ndarray:
    """Query object pose from the reference's: T_q = inv(T_ref_from_query) @ T_r, both (4, 4)
    object-to-camera in metres. ``result`` is a RegistrationResult or a (4, 4) transform."""
    T_rel = result.transformation if isinstance(result, RegistrationResult) else result
    T_rel = check_transform(T_rel, "result.transformation")
    T_r = check_transform(ref_pose, "ref_pose")
    return invert_transform(T_rel) @ T_r
