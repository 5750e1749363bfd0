"""Recipes and their run: which backends propose candidates, when the pool joins, and the one
selection stage over all of them; then ``register(refine=...)`` and the confidence, once.

A recipe is a method's plan: ``sources`` propose first; the ``pool`` members (on ``workers``
threads) join when there is no early stop (``stop_above`` None: they start beside the sources)
or when the first pick's in-set probability is below ``stop_above``; the best ``refine_top``
distinct candidates are refined before each pick. The default ``cvsi`` is the model's candidates
with the pool vfm_fpfh + ppf + support_turns and an early stop, and where the pool runs the
model's candidates with the roles swapped (``reverse``); a classical method is its one
candidate; a method list is its members' picks, refined and picked like any candidates. While a
learned backend proposes, a side thread (``SIDE_WORK``, on a second core) computes what it and
the selection will read: the same results, sooner.
"""
from __future__ import annotations

import copy
from concurrent.futures import ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from time import perf_counter

import numpy as np

from regtool._threads import available_cores, kept_executor, torch_threads
from regtool.backends.named_weights import named_verifier
from regtool.backends.registry import BackendFailure, BackendOutput, Candidate
from regtool.pipeline.selection import Selection, SelectionStage, Verification
from regtool.refine import refine_pose
from regtool.result import RegistrationResult
from regtool.verify import FITNESS_THRESHOLD_REL, evaluate_fit

LIST_REFINE_TOP = 5   # a method list's members' picks: the best this many distinct are refined before its pick


@dataclass
class Recipe:
    """sources: backend names proposing first; pool: names joining per the early stop; stop_above:
    the pool is skipped where the first pick's in-set probability is at least this (None: the
    pool always runs, beside the sources); refine_top: candidates refined before a pick;
    workers: pool threads (None: the cores, at most the pool); num_threads: torch threads;
    reverse: where the pool runs, the learned source's swapped-roles candidates join it."""

    sources: tuple
    pool: tuple = ()
    stop_above: float | None = None
    refine_top: int = 0
    workers: int | None = None
    num_threads: int | None = None
    reverse: bool = False


def recipe_for(backend) -> Recipe:
    """A backend instance -> its recipe: cvsi (and its alias auto) from its options, any other
    backend its one candidate."""
    if backend.name == "auto":     # the deprecated alias: its cvsi
        backend = backend.cvsi
    opts = backend.options
    if backend.name == "cvsi":
        return Recipe(("cvsi",), tuple(opts.pool), opts.stop_above, int(opts.refine_top), opts.workers,
                      opts.num_threads, bool(opts.reverse))
    return Recipe((backend.name,))


@dataclass
class MethodRun:
    """One method's outcome before ``register(refine=...)``: output (its pose in
    output.transformation), ok (False: no backend found a pose; output then says why),
    consensus (the pick's, None without rivals), timings (s)."""

    name: str
    output: BackendOutput
    ok: bool
    consensus: dict | None
    timings: dict


def failure_output(query_view, ref_view, reason: str) -> BackendOutput:
    """Best guess when a backend fails: identity rotation, centres aligned; confidence 0."""
    T = np.eye(4)
    T[:3, 3] = ref_view.centre - query_view.centre
    return BackendOutput(T, query_view.points[:0], ref_view.points[:0], np.zeros((0, 2), np.int64),
                         0.0, info={"failure": reason})


def _finite_candidates(backend, query_view, ref_view, seed: int) -> tuple[list[Candidate], str | None]:
    """(the backend's candidates with a finite pose, each output's transformation set to its pose,
    None) or ([], why there are none)."""
    try:
        candidates = backend.propose(query_view, ref_view, seed)
    except BackendFailure as exc:
        return [], str(exc)
    candidates = [c for c in candidates if np.all(np.isfinite(c.pose))]
    if not candidates:
        return [], "backend returned a non-finite pose"
    for c in candidates:
        c.output.transformation = c.pose
    return candidates, None


def _first_output(backend, query_view, ref_view, seed: int) -> tuple[BackendOutput | None, str | None]:
    """(the BackendOutput of the backend's first finite candidate, its pose in transformation,
    None) or (None, why there is none)."""
    candidates, failure = _finite_candidates(backend, query_view, ref_view, seed)
    return (candidates[0].output, None) if candidates else (None, failure)


def run_method(name: str, backend, backends: dict, stage: SelectionStage, query_view, ref_view,
               seed: int, with_pool: bool = True) -> MethodRun:
    """One method by its recipe. backends: name -> instance for the recipe's pool members;
    ``with_pool=False``: a learned recipe without its pool (as ``pool=None`` runs it)."""
    recipe = recipe_for(backend)
    t0 = perf_counter()
    if recipe.sources == ("cvsi",):
        run = _run_learned(name, backend, recipe, backends, stage, query_view, ref_view, seed, with_pool)
        if name == "auto":       # the alias's info keys
            info, selected = run.output.info, run.output.info.get("selected", "learned_0")
            info.update(p_cvsi=info.get("p_learned"), fallback_run=bool(info.get("pool_run", False)),
                        chosen="cvsi" if selected.startswith("learned_") else selected)
        return run
    out, failure = _first_output(backend, query_view, ref_view, seed)
    if out is None:
        out = failure_output(query_view, ref_view, failure)
        return MethodRun(name, out, False, None, {"estimate": perf_counter() - t0})
    return MethodRun(name, out, "failure" not in out.info, out.info.get("consensus"),
                     {**out.timings, "estimate": perf_counter() - t0})


def learned_rank(name: str, backend, stage: SelectionStage, query_view, ref_view, seed: int) -> float | None:
    """A learned method's candidates on ``stage`` (kept there: its later run does not run the model
    again) -> the highest confidence score among them (the verifier's logit before calibration,
    each scored on its own; the scores are kept on the stage too); None for a method without
    learned candidates."""
    recipe = recipe_for(backend)
    if recipe.sources != ("cvsi",):
        return None
    with torch_threads(recipe.num_threads):
        learned = _proposals(name, backend, stage, query_view, ref_view, seed)
    return float(stage.score(np.stack([c.pose for c in learned]))["confidence_score"].max())


def _proposals(name, backend, stage: SelectionStage, query_view, ref_view, seed: int) -> list:
    """The learned backend's candidates on ``stage``, made once (with the side work beside the
    model) and kept in ``stage.proposals``."""
    key = (name, int(seed))
    if key not in stage.proposals:
        side = _start_side_work(backend, stage, query_view, ref_view, seed)
        try:
            stage.proposals[key] = backend.propose(query_view, ref_view, seed)
        finally:
            wait(side)
        for future in side:
            future.result()
    return stage.proposals[key]


def _run_learned(name, backend, recipe: Recipe, backends: dict, stage: SelectionStage, query_view, ref_view,
                 seed: int, with_pool: bool = True) -> MethodRun:
    """The learned recipe: the model's candidates, the early stop, the pool on threads, the pick.
    The model's candidates are kept on the stage: a second run on it (with the pool, after one
    without) does not run the model again."""
    pool_backends = {n: backends[n] for n in recipe.pool} if with_pool else {}
    workers = min(recipe.workers or available_cores(), max(1, len(pool_backends)))
    t_start = perf_counter()
    with _pool_executor(workers) as executor, torch_threads(recipe.num_threads):
        early = recipe.stop_above is not None and bool(pool_backends)
        futures = {} if early else _start_pool(executor, pool_backends, query_view, ref_view, seed)
        learned = _proposals(name, backend, stage, query_view, ref_view, seed)
        t0 = perf_counter()
        Ts = np.stack([c.pose for c in learned])
        learned_scores = stage.score(Ts) if len(learned) > 1 or (futures or early) else None
        first = stage.select(Ts, [c.source for c in learned], recipe.refine_top, learned_scores) if early else None
        timings = {"select": perf_counter() - t0} if early else {}
        p_learned = first.probability if first is not None else None
        stopped = early and p_learned is not None and p_learned >= recipe.stop_above
        if early and not stopped:
            futures = _start_pool(executor, pool_backends, query_view, ref_view, seed)
        if futures and recipe.reverse:     # beside the pool members, on the calling thread
            t0 = perf_counter()
            reverse = backend.propose_reverse(query_view, ref_view, seed, first_index=len(learned))
            timings["reverse"] = perf_counter() - t0
        else:
            reverse = []
        t1 = perf_counter()
        pool, pool_t, unrefined = _collect_pool(futures, pool_backends)
        t_pool = perf_counter() - t1
        if stopped:
            selection, names, pooled = first, [c.source for c in learned], {}
        else:
            t0 = perf_counter()
            n_scored = len(learned)
            learned = learned + reverse
            names = [c.source for c in learned] + list(pool)
            pooled = pool
            new_poses = [c.pose for c in reverse] + [o.transformation for o in pool.values()]
            if new_poses:
                Ts = np.concatenate([Ts, np.stack(new_poses)])
                scores = {k: np.concatenate([learned_scores[k], v]) for k, v in stage.score(Ts[n_scored:]).items()}
            else:
                scores = learned_scores
            selection = stage.select(Ts, names, recipe.refine_top, scores,
                                     np.array([n in unrefined for n in names]))
            timings["select"] = timings.get("select", 0.0) + perf_counter() - t0
            if first is None and selection.scores is not None:
                p_learned = _best_learned_probability(selection, len(learned))
    out = learned_output(learned, pooled, names, selection, recipe.refine_top)
    out.timings = {**learned[0].output.timings, **timings}
    if selection.refine:
        out.timings["refine_candidates"] = selection.refine.get("seconds", 0.0)
    if pool_backends:
        out.timings.update(pool=t_pool, **pool_t)
        out.info.update(pool_run=not stopped, p_learned=p_learned)
    out.timings["model_and_pool"] = perf_counter() - t_start
    return MethodRun(name, out, True, selection.consensus, dict(out.timings))


# Where the process has a second core, the calling thread's model runs beside a kept side thread
# (``regtool._threads.kept_executor``) that builds, first, what the backend's ``side_work`` names
# (cvsi: the query's backbone maps while the reference is encoded), then what the selection will
# read (``SelectionStage.prepare``). Everything is kept on the views, so the results are the same
# bit for bit (tests/test_speed_reuse.py). False: all on the calling thread (for timing).
SIDE_WORK = True


def _start_side_work(backend, stage: SelectionStage, query_view, ref_view, seed: int) -> list:
    """-> the side thread's Futures (none with SIDE_WORK off or on one core)."""
    if not SIDE_WORK or available_cores() < 2:
        return []
    executor = kept_executor("regtool-side", 1)
    return [executor.submit(work) for work in (backend.side_work(query_view, ref_view, seed), stage.prepare)
            if work is not None]


# The pool members run on threads kept for the process (one set per worker count) instead of
# threads started for every call: under cProfile on a loaded 2-core machine each start waited
# 0.06 s for the new thread to run; outside the profiler the gain is within that machine's noise
# (docs/speed.md). False: a new ThreadPoolExecutor per call (for timing only).
KEEP_POOL_THREADS = True


@contextmanager
def _pool_executor(workers: int):
    """An executor of ``workers`` threads for one call's pool members: the process's kept one
    (KEEP_POOL_THREADS), else a new one shut down on exit. As a ``with ThreadPoolExecutor`` block,
    the block ends only when every task it submitted has ended (an error path included); calls
    sharing the kept threads only queue."""
    if not KEEP_POOL_THREADS:
        with ThreadPoolExecutor(max_workers=workers) as executor:
            yield executor
        return
    submitted = _Submitted(kept_executor("regtool-pool", workers))
    try:
        yield submitted
    finally:
        wait(submitted.futures)


class _Submitted:
    """``submit`` onto a kept executor, remembering the futures (``_pool_executor`` waits for them)."""

    def __init__(self, executor):
        self.executor, self.futures = executor, []

    def submit(self, fn, *args, **kwargs):
        future = self.executor.submit(fn, *args, **kwargs)
        self.futures.append(future)
        return future


def _member_outputs(name: str, backend, query_view, ref_view, seed: int) -> dict:
    """A pool member's poses -> {candidate name: BackendOutput (its pose in transformation)}:
    its first finite candidate under the member's name, or, for a backend with
    ``pool_candidates`` (several poses that only the selection can tell apart), every finite
    candidate under its own source name; {} when it found none."""
    candidates, _ = _finite_candidates(backend, query_view, ref_view, seed)
    if not getattr(backend, "pool_candidates", False):
        return {name: candidates[0].output} if candidates else {}
    return {c.source: c.output for c in candidates}


def _start_pool(executor, pool_backends: dict, query_view, ref_view, seed: int) -> dict:
    """name -> Future of ({candidate name: BackendOutput} of the member, seconds)."""
    def run(name, backend):
        t0 = perf_counter()
        outputs = _member_outputs(name, backend, query_view, ref_view, seed)
        return outputs, perf_counter() - t0

    return {name: executor.submit(run, name, backend) for name, backend in pool_backends.items()}


def _collect_pool(futures: dict, pool_backends: dict) -> tuple[dict, dict, set]:
    """-> ({candidate name: BackendOutput} of the members' poses, in pool order; {f"pool_{name}": s};
    the candidate names the selection leaves unrefined: those of ``refined_candidates`` members)."""
    pool, timings, unrefined = {}, {}, set()
    for name, future in futures.items():
        outputs, seconds = future.result()
        timings[f"pool_{name}"] = seconds
        pool.update(outputs)
        if getattr(pool_backends[name], "refined_candidates", False):
            unrefined.update(outputs)
    return pool, timings, unrefined


def _best_learned_probability(selection: Selection, n_learned: int) -> float:
    """The calibrated probability (on its own) of the best learned candidate of a selection."""
    best = int(np.argmax(selection.scores["total"][:n_learned]))
    return float(selection.scores["probability"][best])


def learned_output(learned: list[Candidate], pool: dict, names: list[str], selection: Selection,
                   refine_top: int) -> BackendOutput:
    """The pick of a learned selection as a BackendOutput: the best learned candidate's output
    (points, correspondences, model info) or, when a pool member won, that member's with the
    learned info kept (T_learned) and the member's info prefixed "pool_"; its pose the pick's
    (refined) pose; info: selected, selection_candidates / _poses / _scores, consensus and
    candidate_refine."""
    if selection.scores is None:     # one candidate: no competition
        out = copy.copy(learned[0].output)
        out.info = dict(out.info)
        out.transformation = selection.pose.copy()
        if refine_top:
            out.info["candidate_refine"] = {k: v for k, v in selection.refine.items() if k != "seconds"}
        return out
    n = len(learned)
    best = learned[int(np.argmax(selection.scores["total"][:n]))].output
    out = copy.copy(best)
    out.info = dict(best.info)
    if selection.index >= n:
        member = pool[names[selection.index]]
        out = BackendOutput(member.transformation, member.query_points, member.ref_points, member.correspondences,
                            member.confidence, info={**best.info, **{f"pool_{k}": v for k, v in member.info.items()
                                                                     if k != "failure"},
                                                     "T_learned": best.transformation.tolist()})
    out.transformation = selection.pose.copy()
    out.confidence = float(selection.probability)
    out.info.update(selected=names[selection.index], selection_candidates=list(names),
                    selection_poses=selection.poses.tolist(),
                    selection_scores={k: [float(x) for x in v] for k, v in selection.scores.items()},
                    consensus=selection.consensus)
    if refine_top:
        out.info["candidate_refine"] = {k: v for k, v in selection.refine.items() if k != "seconds"}
    return out


def select_learned(candidates: list[Candidate], query_view, ref_view, verification: Verification | None = None,
                   refine_top: int = 0, stage: SelectionStage | None = None) -> BackendOutput:
    """Learned candidates alone through the selection stage (``stage``, or a new one of the two
    views and ``verification``) -> the pick as a BackendOutput (as ``register(..., method="cvsi",
    pool=None)`` returns it before its verification)."""
    stage = stage or SelectionStage(query_view, ref_view, verification)
    Ts = np.stack([c.pose for c in candidates])
    selection = stage.select(Ts, [c.source for c in candidates], refine_top)
    out = learned_output(candidates, {}, [c.source for c in candidates], selection, refine_top)
    out.timings = dict(candidates[0].output.timings)
    return out


def run_list(names: list[str], runs: list[MethodRun], stage: SelectionStage) -> MethodRun:
    """A method list: its members' picks as candidates, the best LIST_REFINE_TOP distinct ones
    refined, the highest selection score wins (a failed member does not compete)."""
    ok = [r for r in runs if r.ok]
    if not ok:
        return runs[0]
    Ts = np.stack([r.output.transformation for r in ok])
    selection = stage.select(Ts, [r.name for r in ok], min(LIST_REFINE_TOP, len(ok)) if len(ok) > 1 else 0)
    winner = ok[selection.index]
    out = copy.copy(winner.output)
    out.info = dict(winner.output.info)
    out.transformation = selection.pose.copy()
    members = {}
    for r in runs:
        entry = {"ok": r.ok, **({"failure": r.output.info["failure"]} if not r.ok else {})}
        if r.ok and selection.scores is not None:
            k = ok.index(r)
            entry.update(score=float(selection.scores["total"][k]), probability=float(selection.scores["probability"][k]))
        members[r.name] = entry
    out.info["candidates"] = members
    if selection.refine:
        out.info["candidate_refine"] = {k: v for k, v in selection.refine.items() if k != "seconds"}
    timings = {f"{r.name}_total": sum(v for k, v in r.timings.items() if k in ("estimate", "model_and_pool"))
               for r in runs}
    return MethodRun(winner.name, out, True, selection.consensus, {**winner.timings, **timings})


def finish_result(run: MethodRun, stage: SelectionStage, query_view, ref_view, threshold: float | None,
                  refine: str | None = None, refine_options: dict | None = None,
                  timings: dict | None = None) -> RegistrationResult:
    """A method's pick -> its RegistrationResult: ``refine`` (ICP, kept where the verifier scores
    it at least as high, unless refine_options {"verify": False}), the verification and
    confidence of the returned pose (once), fitness and inlier RMSE at ``threshold`` m."""
    out, info = run.output, dict(run.output.info)
    T = np.asarray(out.transformation, dtype=np.float64)
    timings = {**(timings or {}), **run.timings}
    if refine is not None:
        t0 = perf_counter()
        options = dict(refine_options or {})
        if options.pop("verify", True):
            T, info["refine"] = stage.refine_checked(T, refine, **options)
        else:
            T_refined, info["refine"] = refine_pose(query_view, ref_view, T, method=refine, **options)
            T = T_refined if np.all(np.isfinite(T_refined)) else T
        timings["refine"] = perf_counter() - t0
    t0 = perf_counter()
    probability, terms = stage.verify(T, run.consensus, run.name)
    timings["verify"] = perf_counter() - t0
    backend_confidence = float(np.clip(out.confidence, 0.0, 1.0)) if run.ok else 0.0
    geometric_only = "q2r_consistent" not in terms
    confidence = 0.0 if not run.ok else backend_confidence if geometric_only else float(np.clip(probability, 0.0, 1.0))
    threshold = FITNESS_THRESHOLD_REL * ref_view.extent if threshold is None else float(threshold)
    fitness, rmse = evaluate_fit(query_view, ref_view, T, threshold)
    info.update(verification=terms, backend_confidence=backend_confidence, fitness_threshold=threshold,
                ref_extent=float(ref_view.extent))
    return RegistrationResult(
        transformation=T, method=run.name, fitness=fitness, inlier_rmse=rmse,
        correspondences=np.asarray(out.correspondences, dtype=np.int64).reshape(-1, 2),
        query_points=np.array(out.query_points, dtype=np.float64).reshape(-1, 3),   # copies: a
        ref_points=np.array(out.ref_points, dtype=np.float64).reshape(-1, 3),       # Reference's cache is shared
        confidence=confidence, timings=timings, info=info)


def register_encoded(registrar, queries: list, ref_enc, seed: int = 0, batch_size: int = 8,
                     threshold: float | None = None, verification: Verification | None = None,
                     refine_top: int | None = None) -> list:
    """Several queries (Observations or PreparedViews) against one ``CVSIRegistrar`` reference
    encoding -> list of RegistrationResult, the model run in batches of ``batch_size``; each
    learned-only, selected and verified as ``register(..., method="cvsi", pool=None)`` does."""
    from regtool.backends.cvsi import REFINE_TOP     # torch: loaded with the model only

    verification = verification or Verification(verifier=named_verifier(registrar.weights_name))
    refine_top = REFINE_TOP if refine_top is None else int(refine_top)
    results = []
    for start in range(0, len(queries), batch_size):
        t0 = perf_counter()
        views = [registrar._query_view(q, ref_enc.view) for q in queries[start:start + batch_size]]
        t_pre = (perf_counter() - t0) / len(views)
        for view, candidates in zip(views, registrar.forward_many(views, ref_enc, seed)):
            t1 = perf_counter()
            stage = SelectionStage(view, ref_enc.view, verification)
            out = select_learned(candidates, view, ref_enc.view, refine_top=refine_top, stage=stage)
            run = MethodRun("cvsi", out, True, out.info.get("consensus"),
                            {**out.timings, "select": perf_counter() - t1})
            result = finish_result(run, stage, view, ref_enc.view, threshold, timings={"preprocess": t_pre})
            result.timings["total"] = sum(v for k, v in result.timings.items() if k != "total")
            results.append(result)
    return results
