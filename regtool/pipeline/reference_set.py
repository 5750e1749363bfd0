"""Registration against a ReferenceSet: every reference proposes, one selection decides.

Each reference k runs the method as a single reference would (its candidates, pool, selection,
``refine=`` and verification). Every candidate of every reference (its pick and the candidates
its selection scored) becomes an object pose in the QUERY camera, T_obj_q = inv(T_k) @ P_k, with
P_k the reference's object-to-camera pose, and is scored against EVERY reference j through that
reference's verifier (the relative pose P_j @ inv(T_obj_q)). A candidate's set score is the
noisy-or of its per-reference probabilities, 1 - prod_j (1 - p_j): two references that agree beat
one, and a reference that cannot see the query's side (a low p_j) takes nothing away. With
``refine=``, the pick is refined against the reference that scores it highest (unless it is that
reference's own, already refined, pose). The result is expressed against the reference whose
verifier gives the returned pose the highest calibrated probability, and that probability is its
confidence (no verifier is fitted for reference sets yet: each reference's own one decides).
"""
from __future__ import annotations

from time import perf_counter

import numpy as np

from regtool.geometry.se3 import invert_transform
from regtool.result import RegistrationResult
from regtool.verify import evaluate_fit


def set_candidates(results: list, poses: list) -> tuple[np.ndarray, np.ndarray]:
    """Per-reference results and their object-to-camera poses P_k (4, 4) -> (object poses in the
    query camera (C, 4, 4), the reference each came from (C,)): each result's returned pose first,
    then the candidates its selection scored (``info["selection_poses"]``)."""
    cands, origin = [], []
    for k, (res, P) in enumerate(zip(results, poses)):
        for T in [res.transformation] + [np.asarray(t) for t in res.info.get("selection_poses", [])]:
            cands.append(invert_transform(np.asarray(T, dtype=np.float64)) @ P)
            origin.append(k)
    return np.stack(cands), np.asarray(origin)


def probabilities_per_reference(object_poses: np.ndarray, stages: list, poses: list) -> np.ndarray:
    """(C, 4, 4) query object poses -> (C, K): each one's calibrated probability under each
    reference's verifier (its own, no rivals), scored in one batch per reference."""
    out = np.zeros((len(object_poses), len(stages)))
    inverse = np.stack([invert_transform(T) for T in object_poses])
    for j, (stage, P) in enumerate(zip(stages, poses)):
        out[:, j] = stage.score(P[None] @ inverse)["probability"]
    return out


def register_with_set(reference_set, register_one, refine: str | None = None, refine_options: dict | None = None):
    """The query against every reference of ``reference_set`` (``register_one(reference) ->
    (RegistrationResult, SelectionStage)``, one reference's registration) -> one
    RegistrationResult: ``transformation`` relative to reference ``info["reference_index"]``,
    ``object_pose`` the query's object-to-camera pose in the set's frame; info also holds
    reference_probabilities (K,) of the returned pose, per_reference (each reference's own pick)
    and set_candidates (how many poses competed)."""
    poses = reference_set.poses
    results, stages, seconds = [], [], []
    for reference in reference_set.references:
        t0 = perf_counter()
        res, stage = register_one(reference)
        results.append(res)
        stages.append(stage)
        seconds.append(perf_counter() - t0)
    per_reference = [{"method": r.method, "confidence": float(r.confidence),
                      **({"selected": r.info["selected"]} if "selected" in r.info else {}),
                      **({"failure": r.info["failure"]} if "failure" in r.info else {})} for r in results]
    if len(results) == 1 or all(r.failed for r in results):    # nothing to choose between
        result = results[0]
        result.object_pose = invert_transform(result.transformation) @ poses[0]
        result.info.update(reference_index=0, reference_probabilities=[float(r.confidence) for r in results],
                           per_reference=per_reference, set_candidates=len(results))
        return result
    t0 = perf_counter()
    object_poses, origin = set_candidates(results, poses)
    ok = np.array([not results[k].failed for k in origin])     # a failed reference's pose does not compete
    P = probabilities_per_reference(object_poses, stages, poses)
    combined = np.where(ok, 1.0 - np.prod(1.0 - np.clip(P, 0.0, 1.0), axis=1), -1.0)
    pick = int(np.argmax(combined))
    T_obj_q = object_poses[pick]
    if refine is not None:      # the pick's refinement, against the reference that believes it most
        j = int(np.argmax(P[pick]))
        returned_by_j = pick == int(np.flatnonzero(origin == j)[0])    # already refined by register_one
        if not returned_by_j:
            options = {k: v for k, v in (refine_options or {}).items() if k != "verify"}
            T, _ = stages[j].refine_checked(poses[j] @ invert_transform(T_obj_q), refine, **options)
            T_obj_q = invert_transform(T) @ poses[j]
    verified = [stage.verify(P_j @ invert_transform(T_obj_q), None, r.method)
                for stage, P_j, r in zip(stages, poses, results)]
    final = np.array([p for p, _ in verified])
    j = int(np.argmax(final))
    stage, template = stages[j], results[j]
    T = poses[j] @ invert_transform(T_obj_q)
    fitness, rmse = evaluate_fit(stage.query_view, stage.ref_view, T, float(template.info["fitness_threshold"]))
    info = {k: v for k, v in template.info.items() if k != "failure"}    # the pose is a working reference's
    info.update(verification=verified[j][1], reference_index=j, reference_probabilities=[float(p) for p in final],
                per_reference=per_reference, set_candidates=int(len(object_poses)),
                set_pick_from_reference=int(origin[pick]))
    timings = {**template.timings, **{f"reference_{k}": s for k, s in enumerate(seconds)},
               "set_selection": perf_counter() - t0}
    return RegistrationResult(transformation=T, method=template.method, fitness=fitness, inlier_rmse=rmse,
                              correspondences=template.correspondences, query_points=template.query_points,
                              ref_points=template.ref_points,
                              confidence=float(np.clip(final[j], 0.0, 1.0)),
                              timings=timings, info=info, object_pose=T_obj_q)
