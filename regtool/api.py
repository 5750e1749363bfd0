"""The public registration API: register(), methods(), absolute_pose()."""
from __future__ import annotations

import numbers
from time import perf_counter

import numpy as np

from regtool.backends.registry import (
    BackendFailure,
    BackendOutput,
    available_backends,
    get_backend,
    get_backend_class,
)
from regtool.errors import InputError
from regtool.geometry.se3 import check_transform, invert_transform
from regtool.observation import Observation
from regtool.preprocess import PreprocessOptions, prepare_view, view_from_point_cloud
from regtool.result import RegistrationResult

from regtool.verify.fit import (  # noqa: F401  (FitScorer, evaluate_fit moved to regtool.verify)
    FITNESS_THRESHOLD_REL,
    FITNESS_VOXEL_REL,
    FitScorer,
    evaluate_fit,
)

REFINE_METHODS = ("icp", "point_to_point", "point_to_plane", "colored_icp", "gicp")


def methods() -> list[str]:
    """Names of the registered backends."""
    return available_backends()


def _is_point_cloud(x) -> bool:
    from regtool._o3d import o3d

    return isinstance(x, o3d.geometry.PointCloud)


def _prepare(query, ref, needs_image: bool, method: str, preprocess):
    """-> (query PreparedView, reference PreparedView). ``ref`` may be a regtool.Reference; an
    Observation or PointCloud is wrapped in a fresh one, so both run the same code."""
    from regtool.reference import Reference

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


def _failure_output(query_view, ref_view, reason: str) -> BackendOutput:
    """Best guess when a backend fails: identity rotation, centres aligned; confidence 0."""
    T = np.eye(4)
    T[:3, 3] = ref_view.centre - query_view.centre
    return BackendOutput(T, query_view.points[:0], ref_view.points[:0], np.zeros((0, 2), np.int64),
                         0.0, info={"failure": reason})


def register(query, ref, method="cvsi", refine: str | None = None, seed: int = 0,
             threshold: float | None = None, preprocess=None, refine_options: dict | None = None,
             **options) -> RegistrationResult:
    """Estimate T_ref_from_query: the (4, 4) transform mapping QUERY camera points into the
    REFERENCE camera frame (``P_ref = P_query @ R.T + t``).

    query, ref: Observations (or open3d PointClouds for geometry-only methods), each with the
    object's mask; ``ref`` may be a ``regtool.Reference`` (``prepare_reference``: the reference's
    work is cached for later queries, same result). method: one of ``methods()``, or a list of them: each runs (with ``refine``)
    and the pose the verifier scores best wins (``res.method`` names it; ``res.info["candidates"]``
    holds every method's score). refine: None or one of "icp", "point_to_plane", "colored_icp",
    "gicp" applied after the backend. seed: same inputs and seed give the same result. threshold:
    inlier distance (m) for fitness/inlier_rmse, default 0.02 x the reference extent. preprocess:
    dict of PreprocessOptions. refine_options: dict of ``regtool.refine.RefineOptions`` for
    ``refine`` (e.g. metric ICP levels ``{"levels_m": [(0.05, 0.1), (0.025, 0.025)]}`` for scenes).
    Other keyword options go to the backend(s) and are validated by
    them (with a list of methods: ``{method_name: {option: value}}`` per method).

    Every result is verified by render-and-compare (``regtool.verify``): ``res.info["verification"]``
    holds the terms of the returned pose and ``res.confidence`` is the calibrated probability that
    MSSD < 0.1 x diameter (the backend's own score is kept as ``res.info["backend_confidence"]``).
    Point-cloud inputs have no images to compare with: their confidence is the backend's own.
    """
    t_start = perf_counter()
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"seed: expected a non-negative integer, got {seed!r}")
    if refine is not None and refine not in REFINE_METHODS:
        raise InputError(f"refine: expected None or one of {list(REFINE_METHODS)}, got {refine!r}")
    if refine_options is not None and not isinstance(refine_options, dict):
        raise InputError(f"refine_options: expected a dict of RefineOptions fields, got {type(refine_options).__name__}")
    if refine_options and refine is None:
        raise InputError("refine_options: given without refine=; name the refinement too")
    names = _method_names(method)
    per_method_options = _split_options(names, options)
    t0 = perf_counter()   # imports, model loading and warm-up (first call only): timings["load"], not "total"
    backends = [(name, get_backend_class(name), get_backend(name, per_method_options[name])) for name in names]
    t_load = perf_counter() - t0
    t0 = perf_counter()
    if preprocess is None:
        preprocess = _preprocess_defaults([cls for _, cls, _ in backends])
    query_view, ref_view = _prepare(query, ref, any(cls.needs_image for _, cls, _ in backends),
                                    names[0] if len(names) == 1 else str(names), preprocess)
    t_pre = perf_counter() - t0
    if threshold is None:
        threshold = FITNESS_THRESHOLD_REL * ref_view.extent
    elif not (isinstance(threshold, numbers.Real) and np.isfinite(threshold) and threshold > 0):
        raise InputError(f"threshold: expected a positive distance in metres, got {threshold!r}")

    runs = [_run_backend(name, backend, query_view, ref_view, int(seed), refine, refine_options)
            for name, _, backend in backends]
    best = max(range(len(runs)), key=lambda i: (runs[i]["ok"], runs[i]["score"], -i))
    run = runs[best]
    out, T, info = run["out"], run["T"], run["info"]
    timings = {"preprocess": t_pre, **run["timings"]}
    if len(runs) > 1:
        info["candidates"] = {r["name"]: {"score": r["score"], "confidence": r["confidence"],
                                          **({"failure": r["info"]["failure"]} if "failure" in r["info"] else {})}
                              for r in runs}
        for r in runs:
            timings[f"{r['name']}_total"] = r["timings"]["total_method"]
    timings.pop("total_method", None)

    fitness, rmse = evaluate_fit(query_view, ref_view, T, threshold)
    info["fitness_threshold"] = float(threshold)
    info["ref_extent"] = float(ref_view.extent)
    timings["total"] = perf_counter() - t_start - t_load
    timings["load"] = t_load
    return RegistrationResult(
        transformation=T, method=run["name"], fitness=fitness, inlier_rmse=rmse,
        correspondences=np.asarray(out.correspondences, dtype=np.int64).reshape(-1, 2),
        query_points=np.array(out.query_points, dtype=np.float64).reshape(-1, 3),   # copies: a
        ref_points=np.array(out.ref_points, dtype=np.float64).reshape(-1, 3),       # Reference's cache is shared
        confidence=run["confidence"], timings=timings, info=info)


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


def _run_backend(name, backend, query_view, ref_view, seed: int, refine, refine_options=None) -> dict:
    """One backend's estimate (+ refine), verified: {name, ok, out, T, info, confidence, score, timings}."""
    from regtool.verify import verify_pose

    t0 = perf_counter()
    timings = {}
    try:
        out = backend.estimate(query_view, ref_view, seed)
    except BackendFailure as exc:
        out = _failure_output(query_view, ref_view, str(exc))
    if not np.all(np.isfinite(out.transformation)):
        out = _failure_output(query_view, ref_view, "backend returned a non-finite pose")
    timings.update(out.timings)
    timings["estimate"] = perf_counter() - t0
    T = np.asarray(out.transformation, dtype=np.float64)
    info = dict(out.info)
    ok = "failure" not in info
    backend_confidence = float(np.clip(out.confidence, 0.0, 1.0)) if ok else 0.0

    if refine is not None:
        from regtool.refine import refine_pose

        t1 = perf_counter()
        T_refined, refine_info = refine_pose(query_view, ref_view, T, method=refine, **(refine_options or {}))
        if np.all(np.isfinite(T_refined)):
            T = T_refined
        info["refine"] = refine_info
        timings["refine"] = perf_counter() - t1

    t1 = perf_counter()
    probability, terms = verify_pose(query_view, ref_view, T, consensus=info.get("consensus"))
    timings["verify"] = perf_counter() - t1
    geometric_only = "q2r_consistent" not in terms
    info["verification"] = terms
    info["backend_confidence"] = backend_confidence
    confidence = 0.0 if not ok else backend_confidence if geometric_only else float(np.clip(probability, 0.0, 1.0))
    timings["total_method"] = perf_counter() - t0
    return {"name": name, "ok": ok, "out": out, "T": T, "info": info, "confidence": confidence,
            "score": terms["score"], "timings": timings}


def absolute_pose(result, ref_pose) -> np.ndarray:
    """Query object pose from the reference's: T_q = inv(T_ref_from_query) @ T_r, both (4, 4)
    object-to-camera in metres. ``result`` is a RegistrationResult or a (4, 4) transform."""
    T_rel = result.transformation if isinstance(result, RegistrationResult) else result
    T_rel = check_transform(T_rel, "result.transformation")
    T_r = check_transform(ref_pose, "ref_pose")
    return invert_transform(T_rel) @ T_r
