"""The one selection stage: score candidate poses with one verifier, refine the best distinct
ones (keeping a refinement only where the score rises), pick, and say how sure the pick is.

Every method's candidates go through here (the learned ones, the pool members', a method
list's): ``SelectionStage(query_view, ref_view, verification)``. Scores are functions of a pose
alone, so candidates can be scored in groups (``score``) and the groups concatenated.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from time import perf_counter

import numpy as np

from regtool.errors import InputError
from regtool.geometry.se3 import distinct_poses
from regtool.refine import prepare_refinement, refine_poses
from regtool.scales import check_metric_options
from regtool.verify import PoseVerifier, Verifier, refine_checked, verify_pose
from regtool.verify.consensus import consensus_terms
from regtool.verify.render_compare import TAU_REL

# Candidates refined before the pick differ from every better one by more than this rotation (deg)
# or this translation (x the reference extent).
REFINE_DISTINCT_DEG = 5.0
REFINE_DISTINCT_REL = 0.05
# The candidates' ICP: the coarse levels of regtool.refine (voxel, max distance, x the reference
# extent) with fewer iterations; then the fine level on the pick alone. Point-to-plane both
# (generalized ICP for the candidates failed on tuning challenging pairs: docs/speed.md).
CANDIDATE_REFINE_LEVELS = ((0.04, 0.08), (0.04, 0.04))
CANDIDATE_REFINE_ITERATIONS = 12
CANDIDATE_REFINE_METHOD = "point_to_plane"
PICK_REFINE_LEVELS = ((0.02, 0.02),)
PICK_REFINE_ITERATIONS = 30
PICK_REFINE_METHOD = "point_to_plane"
# Query points per ICP level at most (``RefineOptions.max_source_points``): the candidates' ICP
# took 0.3-4.8 ms per run on 330-1100 points, the pick's 3-29 ms on 1100-3300; capped, the cached
# learned-only call is about 6% shorter, non-inferior on fresh view and challenging pairs and the
# real queries (docs/speed.md).
CANDIDATE_REFINE_MAX_POINTS = 500
PICK_REFINE_MAX_POINTS = 1500


@dataclass
class Verification:
    """How poses are verified: ``verifier`` a verifier JSON path (None: the shipped one);
    ``score_rel`` the depth tolerance (and fitness / coverage distance) x the reference extent, or
    ``score`` the same in metres (wins when given)."""

    verifier: str | None = None
    score_rel: float = TAU_REL
    score: float | None = None

    def __post_init__(self):
        if not (isinstance(self.score_rel, (int, float)) and 0 < self.score_rel < 1):
            raise InputError(f"score_rel: expected a fraction in (0, 1), got {self.score_rel!r}")
        try:
            check_metric_options(self, ("score",))
        except ValueError as exc:
            raise InputError(str(exc)) from exc

    def tau_rel(self, extent: float) -> float:
        return self.score_rel if self.score is None else float(self.score) / float(extent)

    def load(self) -> Verifier:
        return Verifier.load(self.verifier)


@dataclass
class Selection:
    """A pick among candidates: index into the candidates, the (possibly refined) poses (K, 4, 4),
    their scores {name: (K,)}, consensus terms and the in-set probability of the pick that the
    early stop reads (``Verifier.stop_probability``; None for a single candidate), what the
    refinement did."""

    index: int
    poses: np.ndarray
    scores: dict | None
    consensus: dict | None = None
    probability: float | None = None
    refine: dict = field(default_factory=dict)

    @property
    def pose(self) -> np.ndarray:
        return self.poses[self.index]


class SelectionStage:
    """Verification, refinement and the pick for one pair of PreparedViews (query_view, ref_view)."""

    def __init__(self, query_view, ref_view, verification: Verification | None = None):
        self.query_view, self.ref_view = query_view, ref_view
        self.verification = verification or Verification()
        self.verifier = self.verification.load()
        self.tau_rel = self.verification.tau_rel(ref_view.extent)
        self._refined: dict = {}    # (method, levels, iterations, max points, pose bytes) -> (pose, its scores)
        self._scored: dict = {}     # pose bytes -> its scores {name: float}
        self.proposals: dict = {}   # (method, seed) -> a learned backend's candidates on this pair

    # ----------------------------------------------------------------- scores
    def terms(self, Ts: np.ndarray, extended: bool | None = None) -> dict:
        """Ts (K, 4, 4) T_ref_from_query -> the verifier's terms {name: (K,)}; the extended ones
        where ``extended`` (None: wherever a scorer of the verifier reads one)."""
        extended = self.verifier.extended_terms if extended is None else extended
        return PoseVerifier.of_pair(self.query_view, self.ref_view, tau_rel=self.tau_rel,
                                    extended=extended).terms(np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4))

    def score(self, Ts: np.ndarray) -> dict:
        """Ts (K, 4, 4) T_ref_from_query -> {name: (K,)}: verifier (the selection score),
        confidence_score, probability (each pose's calibrated P(MSSD < 0.1 d) on its own),
        fitness, coverage, total (what the pick maximises: the selection score). The extended
        terms are computed only where the selection or confidence scorer reads them (a consensus
        scorer reads them of the pick alone, in ``select``). A pose scored before in this stage
        is not scored again (the scores are a function of the pose alone)."""
        Ts = np.ascontiguousarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
        keys = [T.tobytes() for T in Ts]
        todo = {}                   # pose bytes -> its first row, for the poses not scored yet
        for n, key in enumerate(keys):
            if key not in self._scored and key not in todo:
                todo[key] = n
        if todo:
            new = self._score_new(Ts[list(todo.values())])
            for m, key in enumerate(todo):
                self._scored[key] = {k: v[m] for k, v in new.items()}
        rows = [self._scored[key] for key in keys]
        return {k: np.array([row[k] for row in rows], dtype=np.float64) for k in rows[0]}

    def _score_new(self, Ts: np.ndarray) -> dict:
        terms = self.terms(Ts, self.verifier.extended_per_candidate)
        confidence_score = self.verifier.confidence_scorer(terms)
        scores = {"verifier": self.verifier.scorer(terms), "confidence_score": confidence_score,
                  "probability": self.verifier.probability(confidence_score),
                  "fitness": terms["fitness"], "coverage": terms["coverage"]}
        scores["total"] = np.array(scores["verifier"], dtype=np.float64, copy=True)
        return scores

    def prepare(self) -> None:
        """Build what scoring and refining this pair will read, kept on the views (the verifier's
        images and k-d trees, the ICP levels' clouds): work that can run on another thread while
        the candidates are still being made. The scores and poses are the same either way."""
        for extended in {bool(self.verifier.extended_per_candidate), bool(self.verifier.extended_terms)}:
            verifier = PoseVerifier.of_pair(self.query_view, self.ref_view, tau_rel=self.tau_rel, extended=extended)
            if extended and not verifier.geometric_only:
                verifier.query.point_normal, verifier.ref.point_normal   # noqa: B018 - built on first read
        for method, levels, max_points in ((CANDIDATE_REFINE_METHOD, CANDIDATE_REFINE_LEVELS, CANDIDATE_REFINE_MAX_POINTS),
                                           (PICK_REFINE_METHOD, PICK_REFINE_LEVELS, PICK_REFINE_MAX_POINTS)):
            prepare_refinement(self.query_view, self.ref_view, method, levels=levels, max_source_points=max_points)

    # ------------------------------------------------------------- refinement
    def refine_best(self, Ts: np.ndarray, scores: dict, top: int,
                    unrefined: np.ndarray | None = None) -> tuple[np.ndarray, dict, dict]:
        """ICP of the best candidates, in two steps: the ``top`` best by total that differ from
        every better one by more than REFINE_DISTINCT_DEG or REFINE_DISTINCT_REL x the reference
        extent, by CANDIDATE_REFINE_METHOD at CANDIDATE_REFINE_LEVELS; then the best after that by
        PICK_REFINE_METHOD at PICK_REFINE_LEVELS. A refined pose replaces its candidate (pose and
        scores) where its total is at least the candidate's. -> (new Ts, new scores: copies; info
        {indices, kept, fine_kept}).
        A pose refined at the same levels before, in this stage, is not refined again.
        ``unrefined`` (K,) bool: candidates left as they are (in neither step; they still compete)."""
        unrefined = np.zeros(len(Ts), bool) if unrefined is None else np.asarray(unrefined, bool)
        order = np.argsort(-scores["total"], kind="stable")
        order = order[~unrefined[order]]
        chosen = [int(order[i]) for i in distinct_poses(Ts[order], int(top), REFINE_DISTINCT_DEG,
                                                        REFINE_DISTINCT_REL * float(self.ref_view.extent))]
        Ts, scores = Ts.copy(), {k: np.array(v, copy=True) for k, v in scores.items()}
        kept = self._replace_if_better(Ts, scores, chosen, CANDIDATE_REFINE_METHOD, CANDIDATE_REFINE_LEVELS,
                                       CANDIDATE_REFINE_ITERATIONS, CANDIDATE_REFINE_MAX_POINTS)
        best = int(np.argmax(scores["total"]))
        fine_kept = [False] if unrefined[best] else \
            self._replace_if_better(Ts, scores, [best], PICK_REFINE_METHOD, PICK_REFINE_LEVELS, PICK_REFINE_ITERATIONS,
                                    PICK_REFINE_MAX_POINTS)
        return Ts, scores, {"indices": chosen, "kept": kept, "fine_kept": fine_kept[0]}

    def _replace_if_better(self, Ts, scores, indices, method: str, levels, iterations: int,
                           max_points: int | None) -> list:
        """In place: each candidate of ``indices`` refined by ``method`` at ``levels`` (``iterations``,
        at most ``max_points`` query points per level) replaces Ts[i] and its scores where its
        total is >= the candidate's -> per index, whether it did."""
        keys = [(method, levels, iterations, max_points, Ts[i].tobytes()) for i in indices]
        todo = [n for n, key in enumerate(keys) if key not in self._refined]
        if todo:
            refined, _ = refine_poses(self.query_view, self.ref_view, Ts[[indices[n] for n in todo]],
                                      method, levels=levels, max_iterations=iterations, max_source_points=max_points)
            new = self.score(refined)
            for m, n in enumerate(todo):
                self._refined[keys[n]] = (refined[m], {k: v[m] for k, v in new.items()})
        kept = []
        for key, i in zip(keys, indices):
            pose, new = self._refined[key]
            kept.append(bool(new["total"] >= scores["total"][i]))
            if kept[-1]:
                Ts[i] = pose
                for k in scores:
                    scores[k][i] = new[k]
        return kept

    def refine_checked(self, T: np.ndarray, method: str = "point_to_plane", **refine_options) -> tuple[np.ndarray, dict]:
        """``regtool.refine`` of one pose, kept only where this stage's verifier scores it at
        least as high (``regtool.verify.refine_checked``) -> (pose, refine info with "kept")."""
        return refine_checked(self.query_view, self.ref_view, T, method, self.verifier, self.tau_rel, **refine_options)

    # ------------------------------------------------------------------ pick
    def select(self, Ts: np.ndarray, names: list[str], refine_top: int, scores: dict | None = None,
               unrefined: np.ndarray | None = None) -> Selection:
        """The pick among candidates Ts (K, 4, 4) named ``names``: the best ``refine_top`` refined
        first (``refine_best``), then the highest total (the first of equal maxima), its consensus
        terms and in-set probability. ``unrefined`` (K,) bool: candidates that came refined under
        their backend's own constraints, which the ICP here would drop (``Backend.refined_candidates``):
        they compete as they are. One candidate: no scores; with refine_top it gets
        ``refine_checked`` at regtool.refine's default levels."""
        Ts = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
        if len(Ts) == 1:
            if not refine_top:
                return Selection(0, Ts.copy(), None)
            t0 = perf_counter()
            T, info = self.refine_checked(Ts[0])
            return Selection(0, T[None], None, refine={"indices": [0], "kept": [bool(info.get("kept", False))],
                                                       "refined": [names[0]], "seconds": perf_counter() - t0})
        scores = self.score(Ts) if scores is None else scores
        refine = {}
        if refine_top:
            t0 = perf_counter()
            Ts, scores, refine = self.refine_best(Ts, scores, refine_top, unrefined)
            refine["refined"] = [names[i] for i in refine["indices"]]
            refine["seconds"] = perf_counter() - t0
        pick = int(np.argmax(scores["total"]))
        consensus = consensus_terms(Ts, scores["total"], pick, self.query_view.points, self.ref_view.extent, names)
        probability = self.verifier.stop_probability(self.terms(Ts[pick][None]), consensus)
        return Selection(pick, Ts, scores, consensus, float(probability), refine)

    # ------------------------------------------------------------ confidence
    def verify(self, T: np.ndarray, consensus: dict | None = None, method: str | None = None) -> tuple[float, dict]:
        """The calibrated P(MSSD < 0.1 d) of the pose ``method`` returned (given its rivals when
        ``consensus``) and its verification terms (``regtool.verify.verify_pose``)."""
        return verify_pose(self.query_view, self.ref_view, T, self.verifier, consensus, self.tau_rel, method)
