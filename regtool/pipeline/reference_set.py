"""Registration against a ReferenceSet: the references propose, one selection decides.

Each reference k that runs does what a single reference would (its candidates, pool, selection,
``refine=`` and verification); by default (``ReferenceSet.order``, ``stop_above``) the references
are ranked by their learned candidates first and run best first until the set verifier's
probability of the best candidate so far reaches ``stop_above``. Every candidate of every
reference (its pick and the candidates its selection scored) becomes an object pose in the QUERY
camera, T_obj_q = inv(T_k) @ P_k, with P_k the reference's object-to-camera pose, and is scored
against EVERY reference j through that reference's verifier (the relative pose P_j @
inv(T_obj_q)). A candidate's set score is the noisy-or of its per-reference probabilities, 1 -
prod_j (1 - p_j): two references that agree beat one, and a reference that cannot see the query's
side (a low p_j) takes nothing away; the highest wins, unless the set's verifier
(``regtool.verify.set_scoring``, ``ReferenceSet.set_verifier``) picks by its own score. With
``refine=``, the pick is refined against the reference that scores it highest (unless it is that
reference's own, already refined, pose). The result is expressed against the reference whose
verifier gives the returned pose the highest calibrated probability; its confidence is the set
verifier's probability of the returned pose (from what every reference says of it and where each
camera is), or without a set verifier that highest probability.
"""
from __future__ import annotations

from time import perf_counter

import numpy as np

from regtool.errors import InputError
from regtool.geometry.se3 import invert_transform, transform_points
from regtool.result import RegistrationResult
from regtool.verify import evaluate_fit
from regtool.verify.set_scoring import resolve_set_verifier, set_features


def relative_candidates(result) -> np.ndarray:
    """One reference's RegistrationResult -> its candidates (C, 4, 4) T_ref_from_query: the
    returned pose first, then the candidates its selection scored (``info["selection_poses"]``)."""
    Ts = [result.transformation] + [np.asarray(t) for t in result.info.get("selection_poses", [])]
    return np.stack([np.asarray(T, dtype=np.float64) for T in Ts])


def probabilities_per_reference(object_poses: np.ndarray, stages: list, poses: list, own: int | None = None,
                                own_relative: np.ndarray | None = None) -> np.ndarray:
    """(C, 4, 4) query object poses -> (C, K): each one's calibrated probability under each
    reference's verifier (its own, no rivals), scored in one batch per reference. ``own``: the
    reference the candidates came from, with ``own_relative`` (C, 4, 4) their relative poses to it
    as its selection scored them (so that stage looks its scores up instead of scoring again)."""
    out = np.zeros((len(object_poses), len(stages)))
    inverse = np.stack([invert_transform(T) for T in object_poses])
    for j, (stage, P) in enumerate(zip(stages, poses)):
        relative = own_relative if j == own and own_relative is not None else P[None] @ inverse
        out[:, j] = stage.score(relative)["probability"]
    return out


SKIP_FAR_MIN_SCORE = 0.5    # skip_far_deg trusts a candidate whose set score is at least this


def _camera_directions(poses: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(N, 4, 4) object-to-camera poses -> (N, 3) unit vectors from the object's centre (3,) to
    each camera's centre, in the object frame."""
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    d = -np.einsum("nji,nj->ni", R, t) - centre           # camera centre -R^T t, less the object's
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def gaps_to_references(object_poses: np.ndarray, poses: list, centre: np.ndarray) -> np.ndarray:
    """(C, 4, 4) query object poses, K reference poses, the object's centre (3,) in the set's
    frame -> (C, K) viewing gaps (deg) between the query camera each pose implies and each reference's."""
    queries = _camera_directions(np.asarray(object_poses, dtype=np.float64).reshape(-1, 4, 4), centre)
    references = _camera_directions(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4), centre)
    return np.degrees(np.arccos(np.clip(queries @ references.T, -1.0, 1.0)))


def viewing_gap_deg(T_obj_q: np.ndarray, P: np.ndarray, centre: np.ndarray) -> float:
    """The angle (deg) at the object's centre ``centre`` (3,) (object frame, metres) between the
    query camera of object pose T_obj_q and the camera of reference pose P (both (4, 4)
    object-to-camera): how far round the object one camera is from the other."""
    return float(gaps_to_references(np.asarray(T_obj_q)[None], [P], centre)[0, 0])


def _far_from_query(scored: list, pose: np.ndarray, centre: np.ndarray, skip_far_deg: float | None) -> bool:
    """Whether the best candidate so far (set score >= SKIP_FAR_MIN_SCORE) puts the query camera
    more than ``skip_far_deg`` round the object from the camera of reference pose ``pose``."""
    if skip_far_deg is None or not scored:
        return False
    candidates, _, score = max(scored, key=lambda entry: entry[2].max())
    best = int(np.argmax(score))
    return bool(score[best] >= SKIP_FAR_MIN_SCORE and viewing_gap_deg(candidates[best], pose, centre) > skip_far_deg)


def _named_stage(stage_for, reference, k: int):
    """stage_for(reference), its InputError (a view that preprocessing empties) naming ref[k]."""
    try:
        return stage_for(reference)
    except InputError as exc:
        raise InputError(f"ref[{k}] of the reference set: {exc}") from exc


def _sure_alone(result, skip_pools_above: float | None) -> bool:
    """Whether a reference's own learned pick reached ``skip_pools_above`` by the in-set
    probability its early stop read (``info["p_learned"]``)."""
    p = result.info.get("p_learned")
    return skip_pools_above is not None and not result.failed and p is not None and p >= skip_pools_above


# With ``pool_references`` the pools run, after every reference's learned candidates, only when the
# best set score is below this (one reference's early stop when pool_references was measured:
# docs/capturing_references.md; regtool.backends.cvsi.STOP_ABOVE is lower now).
POOL_BELOW = 0.75


def register_with_set(reference_set, stage_for, run_on, refine: str | None = None,
                      refine_options: dict | None = None, rank_on=None) -> RegistrationResult:
    """The query against the references of ``reference_set`` -> one RegistrationResult:
    ``transformation`` relative to reference ``info["reference_index"]``, ``object_pose`` the
    query's object pose in the set's frame; info also holds reference_probabilities (K,)
    of the returned pose, per_reference (each reference's own pick, or skipped), references_run,
    set_candidates (how many poses competed; with two or more references run, every one of them:
    set_candidate_poses (C, 4, 4) query object poses, set_candidate_probabilities (C, K),
    set_candidate_origin (C,) the reference that proposed it, set_candidate_features (C, F) what
    the set verifier reads, ``regtool.verify.set_scoring``), with pool_references, pool_run_on
    (the references the pool ran on) and, ordered, reference_ranks (K,) and reference_order.

    stage_for(reference) -> (SelectionStage, preparation seconds), cheap, done for every
    reference; run_on(stage, seconds, with_pool=True) -> the method's RegistrationResult on that
    stage (the model and pool: the expensive part); rank_on(stage) -> the best learned confidence
    score of the method on that stage, or None (``reference_set.order == "learned"``: every
    reference ranked first, then run best first; a None keeps the set order). References run in
    that order; with
    ``reference_set.stop_above`` the rest are skipped as soon as the set verifier's probability of
    the best candidate (scored against EVERY reference; without a set verifier, its set score)
    reaches it. With ``reference_set.pool_references`` = n every
    reference runs without its pool first; then, only if the best set score is below POOL_BELOW,
    the method runs with its pool on the n references that give the best candidate the highest
    probabilities (their model's candidates kept from the first run), whose candidates replace
    theirs. With ``reference_set.skip_pools_above`` = p, a reference that runs after one whose own
    learned pick reached p (``info["p_learned"]``, what a learned method's early stop reads) runs
    without its pool (per_reference: pool_skipped)."""
    poses, K = reference_set.poses, len(reference_set)
    stop_above = getattr(reference_set, "stop_above", None)
    skip_far_deg = getattr(reference_set, "skip_far_deg", None)
    pool_references = getattr(reference_set, "pool_references", None) if K > 1 else None
    skip_pools_above = getattr(reference_set, "skip_pools_above", None)
    prepared = [_named_stage(stage_for, reference, k) for k, reference in enumerate(reference_set.references)]
    stages = [stage for stage, _ in prepared]
    # the object's centre in its frame (any frame), from the first reference's view
    centre = transform_points(invert_transform(poses[0]), stages[0].ref_view.centre[None])[0] if K > 1 else None
    results, seconds, far = {}, {}, []
    without_pool = []       # references run without their pool after one sure of its learned pick
    scored = {}     # reference k -> (its candidates (C, 4, 4), their probabilities (C, K), set scores (C,))
    t_select = 0.0

    def score_candidates(k: int) -> None:
        relative = relative_candidates(results[k])
        candidates = np.stack([invert_transform(T) @ poses[k] for T in relative])
        P_k = probabilities_per_reference(candidates, stages, poses, own=k, own_relative=relative)
        # the noisy-or set score; a failed reference's poses do not compete
        score = np.full(len(P_k), -1.0) if results[k].failed else 1.0 - np.prod(1.0 - np.clip(P_k, 0.0, 1.0), axis=1)
        scored[k] = (candidates, P_k, score)

    set_verifier = resolve_set_verifier(getattr(reference_set, "set_verifier", None))

    def best_candidate() -> tuple[int, int]:
        """(reference k, row i in scored[k]) of the candidate with the highest set score so far."""
        k = max(scored, key=lambda j: scored[j][2].max())
        return k, int(np.argmax(scored[k][2]))

    def best_set_score() -> float:
        k, i = best_candidate()
        return float(scored[k][2][i])

    def stop_confidence() -> float:
        """The set verifier's probability of the best candidate so far (the confidence a stop now
        would return, before the pick's refinement); without a set verifier, its set score."""
        if set_verifier is None:
            return best_set_score()
        k, i = best_candidate()
        features = set_features(scored[k][1][i:i + 1], gaps_to_references(scored[k][0][i:i + 1], poses, centre),
                                np.array([k]))
        return float(set_verifier.probability(set_verifier.score(features))[0])

    pool_run_on = []
    run_order, ranks = list(range(K)), None
    if getattr(reference_set, "order", None) == "learned" and rank_on is not None and K > 1:
        t0 = perf_counter()
        ranks = [rank_on(stage) for stage in stages]
        if all(r is not None for r in ranks):
            run_order = sorted(range(K), key=lambda k: -ranks[k])
        seconds["rank"] = perf_counter() - t0
    for k in run_order:
        if _far_from_query(list(scored.values()), poses[k], centre, skip_far_deg):
            far.append(k)
            continue
        t0 = perf_counter()
        with_pool = pool_references is None and not any(_sure_alone(r, skip_pools_above) for r in results.values())
        results[k] = run_on(*prepared[k], with_pool=with_pool)
        if pool_references is None and not with_pool:
            without_pool.append(k)
        seconds[f"reference_{k}"] = perf_counter() - t0
        if K == 1:
            break
        t0 = perf_counter()
        score_candidates(k)
        t_select += perf_counter() - t0
        if stop_above is not None and stop_confidence() >= stop_above:
            break
    if pool_references is not None and best_set_score() < POOL_BELOW:
        best, i = best_candidate()
        belief = scored[best][1][i]           # (K,) of the best candidate
        pool_run_on = [int(j) for j in np.argsort(-belief, kind="stable")[:pool_references]]
        for j in pool_run_on:
            t0 = perf_counter()
            results[j] = run_on(*prepared[j])
            seconds[f"reference_{j}_pool"] = perf_counter() - t0
            t0 = perf_counter()
            score_candidates(j)
            t_select += perf_counter() - t0
    per_reference = [{"method": results[k].method, "confidence": float(results[k].confidence),
                      **({"selected": results[k].info["selected"]} if "selected" in results[k].info else {}),
                      **({"failure": results[k].info["failure"]} if "failure" in results[k].info else {}),
                      **({"pool_skipped": True} if k in without_pool else {})}
                     if k in results else {"skipped": True, **({"far": True} if k in far else {})} for k in range(K)]
    if K == 1 or all(r.failed for r in results.values()):    # nothing to choose between
        result = results[0]
        result.object_pose = invert_transform(result.transformation) @ poses[0]
        result.info.update(reference_index=0, reference_probabilities=[float(r.confidence) for r in results.values()],
                           per_reference=per_reference, set_candidates=len(results), references_run=len(results))
        return result
    t0 = perf_counter()
    order = sorted(scored)
    object_poses = np.concatenate([scored[k][0] for k in order])
    P = np.concatenate([scored[k][1] for k in order])
    combined = np.concatenate([scored[k][2] for k in order])
    origin = np.concatenate([np.full(len(scored[k][0]), k) for k in order])
    features = set_features(P, gaps_to_references(object_poses, poses, centre), origin)
    if set_verifier is not None and set_verifier.picks:     # a failed reference's poses do not compete
        combined = np.where(combined < 0, -np.inf, set_verifier.score(features))
    pick = int(np.argmax(combined))
    T_obj_q = object_poses[pick]
    method = results[int(origin[pick])].method
    if refine is not None:      # the pick's refinement, against the reference that believes it most
        j = int(np.argmax(P[pick]))
        returned_by_j = j in results and pick == int(np.flatnonzero(origin == j)[0])   # already refined
        if not returned_by_j:
            options = {k: v for k, v in (refine_options or {}).items() if k != "verify"}
            T, _ = stages[j].refine_checked(poses[j] @ invert_transform(T_obj_q), refine, **options)
            T_obj_q = invert_transform(T) @ poses[j]
    confidence = None
    if set_verifier is not None:
        pose_features = features[pick:pick + 1]
        if not np.array_equal(T_obj_q, object_poses[pick]):     # refined: what the references say of it now
            pose_features = set_features(probabilities_per_reference(T_obj_q[None], stages, poses),
                                         gaps_to_references(T_obj_q[None], poses, centre), origin[pick:pick + 1])
        confidence = float(set_verifier.probability(set_verifier.score(pose_features))[0])
    verified = [stage.verify(P_j @ invert_transform(T_obj_q), None, method) for stage, P_j in zip(stages, poses)]
    final = np.array([p for p, _ in verified])
    j = int(np.argmax(final))
    stage = stages[j]
    template = results.get(j, results[int(origin[pick])])
    T = poses[j] @ invert_transform(T_obj_q)
    fitness, rmse = evaluate_fit(stage.query_view, stage.ref_view, T, float(template.info["fitness_threshold"]))
    info = {k: v for k, v in template.info.items() if k != "failure"}    # the pose is a working reference's
    info.update(verification=verified[j][1], reference_index=j, reference_probabilities=[float(p) for p in final],
                per_reference=per_reference, set_candidates=int(len(object_poses)),
                set_pick_from_reference=int(origin[pick]), references_run=len(results),
                set_candidate_poses=object_poses, set_candidate_probabilities=P, set_candidate_origin=origin,
                set_candidate_features=features,
                **({"pool_run_on": pool_run_on} if pool_references is not None else {}),
                **({"reference_ranks": ranks, "reference_order": run_order} if ranks is not None else {}))
    timings = {**template.timings, **seconds, "set_selection": t_select + perf_counter() - t0}
    return RegistrationResult(transformation=T, method=method, fitness=fitness, inlier_rmse=rmse,
                              correspondences=template.correspondences, query_points=template.query_points,
                              ref_points=template.ref_points,
                              confidence=float(np.clip(final[j] if confidence is None else confidence, 0.0, 1.0)),
                              timings=timings, info=info, object_pose=T_obj_q)
