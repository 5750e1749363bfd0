"""Backend "cvsi": the learned CVSI + GeoTransformer coarse-to-fine registration model.

    res = regtool.register(q, r, method="cvsi", weights="model.pt", device="cpu")

Algorithm: masked crops -> frozen backbone tokens -> CVSI -> coarse decoder -> pose hypotheses
from sampled triplets -> fine decoder on denser points after coarse alignment -> weighted SVD.
A coarse-only model (as shipped) instead keeps the best of its ``verify`` best distinct
hypotheses and the ``pool`` backends' poses by the render-and-compare verifier
(``regtool.verify``: each view's points seen by the other camera, depth consistency, free-space
violations, silhouette and colour agreement), which needs no ground truth. Before that pick, the
``refine_top`` best distinct candidates get a coarse point-to-plane ICP, each kept where the
verifier rates it higher (near misses become right poses, and a right pose that ranked second can
win), and the pick then gets ICP's fine level, checked the same way.
Inference only: eval mode, ``torch.inference_mode()``, no ground truth anywhere. The model
(and its weights) load once per (weights, device). For many queries against one reference
(several instances in an image, a video), encode the reference once:

    reg = CVSIRegistrar("model.pt")
    ref_enc = reg.encode_reference(ref_obs)
    results = reg.register_many([q1, q2, q3], ref_enc)     # one batch; list of RegistrationResult
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from time import perf_counter

import numpy as np
import torch

from regtool.backends.registry import Backend, BackendOutput, register_backend
from regtool.errors import InputError

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
# weights name -> (checkpoint, the verifier fitted on that model's candidates), in WEIGHTS_DIR
NAMED_WEIGHTS = {"b0": ("cvsi_default.pt", "verifier.json")}
DEFAULT_WEIGHTS_NAME = "b0"
DEFAULT_WEIGHTS = WEIGHTS_DIR / NAMED_WEIGHTS[DEFAULT_WEIGHTS_NAME][0]
POOL_BACKENDS = ("vfm_fpfh", "fpfh_ransac", "fpfh_fgr", "ppf")
SELECT_MAX_POINTS = 1000   # points of each cloud that score the candidates (regtool.verify)
SELECT_AGREEMENT_WEIGHT = 0.0   # on the model's agreement, added to the verifier's score
REFINE_TOP = 5                  # default refine_top (CVSIRegistrar.refine_candidates): on the 120 + 120
                                # validation pairs of the model card, (AR_MSSD+AR_MSPD)/2 of refine_top
                                # 0 / 1 / 3 / 5: 71.4 / 72.4 / 77.2 / 77.9 (view pairs), 47.9 / 51.4 /
                                # 54.7 / 56.3 (challenging)
REFINE_DISTINCT_DEG = 5.0       # candidates refined by ``refine_top`` differ from each better one by more
REFINE_DISTINCT_REL = 0.05      # than this rotation, or this translation x the reference extent
CANDIDATE_REFINE_LEVELS = ((0.04, 0.08), (0.04, 0.04))   # the candidates' ICP: regtool.refine's coarse levels,
PICK_REFINE_LEVELS = ((0.02, 0.02),)                     # then its fine level on the pick alone
CANDIDATE_REFINE_ITERATIONS = 12  # ICP iterations per coarse level of the candidates (the pick's fine level
                                  # keeps regtool.refine's 30). Against 30, on the model card's 200 view + 200
                                  # challenging validation pairs and 30 real-like: the default's
                                  # (AR_MSSD+AR_MSPD)/2 79.3 / 56.1 / 70.7 vs 78.8 / 54.8 / 69.5, learned-only
                                  # 74.6 / 52.9 / 70.8 vs 74.7 / 51.2 / 67.5; the refinement stage 15-25% faster
PICK_REFINE_ITERATIONS = 30
STOP_ABOVE = 0.75               # default stop_above: the pool is skipped where the learned-only (refined)
                                # pick's calibrated probability is >= this; on the model card's 200 view +
                                # 200 challenging validation pairs it was skipped on 56% / 5% of them, for
                                # (AR_MSSD+AR_MSPD)/2 78.8 / 54.8 at 30 candidate ICP iterations (pool always
                                # on: 77.8 / 54.8; 0.7: 78.3 / 54.7; 0.8: 78.9 / 54.8)


def resolve_weights(weights) -> Path:
    """weights option (None, a NAMED_WEIGHTS name or a path) -> an existing checkpoint path, or a
    clear InputError."""
    if weights is None:
        if DEFAULT_WEIGHTS.is_file():
            return DEFAULT_WEIGHTS
        raise InputError("weights: no trained CVSI weights ship with this install yet "
                         f"({DEFAULT_WEIGHTS} is missing); pass weights=PATH to a CVSI checkpoint")
    if isinstance(weights, str) and weights in NAMED_WEIGHTS:
        path = WEIGHTS_DIR / NAMED_WEIGHTS[weights][0]
        if not path.is_file():
            raise InputError(f"weights: {weights!r} names {path}, which this install lacks")
        return path
    path = Path(weights).expanduser()
    if isinstance(weights, str) and not path.suffix and len(path.parts) == 1 and not path.exists():
        raise InputError(f"weights: unknown name {weights!r}; the shipped weights are {sorted(NAMED_WEIGHTS)} "
                         "(or pass a checkpoint path)")
    if not path.is_file():
        raise InputError(f"weights: checkpoint file {str(path)!r} does not exist")
    return path


def resolve_device(device) -> torch.device:
    """"cpu", "cuda" or "cuda:N" -> torch.device, an InputError if unavailable."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"device: expected 'cpu' or 'cuda', got {device!r}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("device: 'cuda' requested but no CUDA device is available")
    return dev


@dataclass
class ReferenceEncoding:
    """A reference view prepared once: its PreparedView, sampled inputs and model encoding."""

    view: object
    inputs: dict
    encoding: dict
    seed: int
    timings: dict


class CVSIRegistrar:
    """Loads a CVSI checkpoint once and registers queries against encoded references.

    model: a checkpoint path or a CVSIRegistrationModel; device: "cpu" | "cuda"; verify: how many
    distinct coarse hypotheses of the model (best learned inlier scores first) compete in the
    selection (``selection_scores``; 1: the model's own best; models with a fine stage always
    refine the model's own best); score_rel: the verifier's depth tolerance and the inlier distance
    of fitness and coverage, x the reference extent; verifier: a verifier JSON (None: the shipped one);
    refine_top: how many of the best distinct candidates get a verifier-checked point-to-plane ICP
    before the final pick (``refine_candidates``; 0: none; the pick then gets ICP's fine level).
    """

    def __init__(self, model=None, device="cpu", verify: int = 32, score_rel: float = 0.03, verifier=None,
                 score: float | None = None, refine_top: int = REFINE_TOP):
        from regtool.models.model import CVSIRegistrationModel, load_checkpoint

        if not isinstance(verify, int) or isinstance(verify, bool) or verify < 1:
            raise InputError(f"verify: expected a positive integer, got {verify!r}")
        if not isinstance(refine_top, int) or isinstance(refine_top, bool) or refine_top < 0:
            raise InputError(f"refine_top: expected a non-negative integer, got {refine_top!r}")
        self.refine_top = refine_top
        if not 0 < score_rel < 1:
            raise InputError(f"score_rel: expected a fraction in (0, 1), got {score_rel}")
        if verifier is None and isinstance(model, str) and model in NAMED_WEIGHTS:   # the weights' own verifier
            verifier = str(WEIGHTS_DIR / NAMED_WEIGHTS[model][1])
        self.verify, self.score_rel, self.verifier_path = verify, score_rel, verifier
        self.score = score            # metres: replaces score_rel x the reference extent (regtool.scales)
        self.device = resolve_device(device)
        if isinstance(model, CVSIRegistrationModel):
            self.model = model.to(self.device).eval()
        else:
            self.model = load_checkpoint(resolve_weights(model), device=self.device)
        self.config = self.model.config
        self.model.backbone.to(self.device)

    # --------------------------------------------------------------- views
    def _ref_view(self, ref):
        from regtool.observation import Observation
        from regtool.preprocess import prepare_view

        return prepare_view(ref, name="ref") if isinstance(ref, Observation) else ref

    def _query_view(self, query, ref_view):
        from regtool.observation import Observation
        from regtool.preprocess import prepare_view

        if isinstance(query, Observation):
            return prepare_view(query, ref_extent=ref_view.extent, name="query")
        return query

    def _inputs(self, view, seed):
        """The model's inputs of one view (regtool.models.inputs.view_inputs) with its backbone
        tokens (C, h, w) under "tokens" instead of the crop, and the seconds the backbone took
        (0 when its maps were already kept on the view: ``view_stage_maps``, shared with a pool
        member on the same crop)."""
        from regtool.models.backbone import view_stage_maps
        from regtool.models.crops import cached_crop
        from regtool.models.inputs import view_inputs

        if view.rgb is None or view.pixels is None:
            raise InputError("query/ref.rgb: method 'cvsi' needs RGB-D Observations with rgb")
        size, backbone = self.config.crop_size, self.model.backbone
        inputs = view_inputs(view, self.config, seed, crop=cached_crop(view, size), fine=self.model.fine is not None)
        t0 = perf_counter()
        maps = view_stage_maps(view, backbone, self.config.backbone_weights, size, device=self.device)
        inputs["tokens"] = backbone.fuse_stages(maps)[0]
        inputs.pop("crop")
        return inputs, perf_counter() - t0

    # --------------------------------------------------------------- API
    def encode_reference(self, ref, seed: int = 0) -> ReferenceEncoding:
        """ref: Observation or PreparedView -> ReferenceEncoding (reuse it for many queries)."""
        t0 = perf_counter()
        view = self._ref_view(ref)
        with torch.inference_mode():
            inputs, t_backbone = self._inputs(view, seed)
            t1 = perf_counter()
            batch = {f"{k}_r": v[None].to(self.device) for k, v in inputs.items() if not k.startswith("idx")}
            enc = self.model.encode_reference(batch)
        timings = {**enc["timings"], "inputs_ref": t1 - t0 - t_backbone, "backbone_ref": t_backbone}
        return ReferenceEncoding(view, inputs, enc, seed, timings)

    def estimate_many(self, query_views: list, ref_enc: ReferenceEncoding, seed: int = 0,
                      pools: list | None = None) -> list[BackendOutput]:
        """PreparedViews of B queries (one batch) -> B BackendOutputs against ``ref_enc``.
        pools: per query, {name: BackendOutput} of other backends' poses that join the selection."""
        state = self.forward_many(query_views, ref_enc, seed)
        return [self.select(state, b, (pools[b] if pools else None) or {}) for b in range(len(query_views))]

    def forward_many(self, query_views: list, ref_enc: ReferenceEncoding, seed: int = 0) -> dict:
        """The model's forward of B queries against ``ref_enc`` (no selection yet) -> a state for
        ``select``: {out, batch, views, inputs, ref_enc, stage_timings (per query, s)}."""
        from regtool.models.inputs import collate

        t0 = perf_counter()
        with torch.inference_mode():
            q_inputs, t_backbone = zip(*[self._inputs(v, seed) for v in query_views])
            batch = collate([{f"{k}_q": v for k, v in d.items() if not k.startswith("idx")} for d in q_inputs])
        batch = {k: v.to(self.device) for k, v in batch.items()}
        t_inputs = perf_counter() - t0 - sum(t_backbone)
        with torch.inference_mode():
            out = self.model.forward_query(batch, ref_enc.encoding, compute_poses=True, seed=seed,
                                           n_candidates=1 if self.model.fine is not None else self.verify)
        B = len(query_views)
        stage_t = {k: v / B for k, v in out["timings"].items()
                   if k in ("cvsi", "decoder", "hypotheses", "fine")}
        stage_t["backbone"] = (sum(t_backbone) + ref_enc.timings.get("backbone_ref", 0.0)) / B
        stage_t["inputs"] = t_inputs / B + ref_enc.timings.get("inputs_ref", 0.0) / B
        stage_t["encode_ref"] = ref_enc.timings.get("encode_ref", 0.0) / B
        return {"out": out, "batch": batch, "views": query_views, "inputs": list(q_inputs), "ref_enc": ref_enc,
                "stage_timings": stage_t, "learned_scores": {}, "refined": {}}

    def select(self, state: dict, b: int, pool: dict | None = None) -> BackendOutput:
        """Query b of a ``forward_many`` state -> its BackendOutput, selected among its learned
        candidates and the ``pool`` {name: BackendOutput}, the best ``refine_top`` of them refined
        first; the learned candidates' scores, and each refinement, are computed once per state
        (a second call with a pool scores and refines only new poses)."""
        t0 = perf_counter()
        output = self._select(b, state["out"], state["batch"], state["views"][b], state["inputs"][b],
                              state["ref_enc"], pool or {}, state["learned_scores"], self.refine_top,
                              state["refined"].setdefault(b, {}))
        output.timings = {**state["stage_timings"], **output.timings, "select": perf_counter() - t0}
        return output

    def _select(self, b, out, batch, view, inp, ref_enc, pool: dict, learned_cache: dict | None = None,
                refine_top: int = 0, refined_cache: dict | None = None) -> BackendOutput:
        """Query b's output: the best by ``selection_scores`` of its learned candidates and the
        ``pool`` backends' outputs (the first of equal maxima; no scoring for a single candidate).
        Every score is a function of its own pose alone, so the learned and the pool poses are
        scored apart (the learned ones once per query, kept in ``learned_cache[b]``). The
        confidence is the verifier's probability of the pick given its rivals (info["consensus"],
        ``regtool.verify.consensus``). With ``refine_top``, ``refine_candidates`` first replaces
        the best candidates by their refined poses where the verifier rates those higher
        (``refined_cache``: refinements of earlier calls, see refine_candidates)."""
        from regtool.verify import Verifier
        from regtool.verify.consensus import consensus_terms

        learned = self._learned_poses(b, out)
        names = [f"learned_{k}" for k in range(len(learned))] + list(pool)
        Ts = np.concatenate([learned, np.stack([o.transformation for o in pool.values()])]) if pool else learned
        if len(Ts) == 1:
            output = self._output(b, out, view, inp, ref_enc, 0)
            return self._refine_single(output, view, ref_enc) if refine_top else output
        matches = {k: v[b:b + 1] for k, v in out["coarse_match"].items()}
        learned_cache = {} if learned_cache is None else learned_cache
        if b not in learned_cache:
            learned_cache[b] = self.selection_scores(learned, view, ref_enc, batch["pts_c_q"][b:b + 1], matches)
        scores = learned_cache[b]
        if pool:
            pooled = self.selection_scores(Ts[len(learned):], view, ref_enc, batch["pts_c_q"][b:b + 1], matches)
            scores = {k: np.concatenate([scores[k], pooled[k]]) for k in scores}
        refine_info, t_refine = {}, 0.0
        if refine_top:
            t0 = perf_counter()
            Ts, scores, refine_info = self.refine_candidates(Ts, scores, refine_top, view, ref_enc,
                                                             batch["pts_c_q"][b:b + 1], matches, refined_cache)
            t_refine = perf_counter() - t0
        pick = int(np.argmax(scores["total"]))
        output = self._output(b, out, view, inp, ref_enc, int(np.argmax(scores["total"][:len(learned)])))
        if pick >= len(learned):
            output = _pool_output(pool[names[pick]], output)
        output.transformation = Ts[pick].copy()
        consensus = consensus_terms(Ts, scores["total"], pick, view.points, ref_enc.view.extent, names)
        output.confidence = Verifier.load(self.verifier_path).probability_in_set(scores["confidence_score"][pick], consensus)
        output.info.update(selected=names[pick], selection_candidates=names, selection_poses=Ts.tolist(),
                           selection_scores={k: [float(x) for x in v] for k, v in scores.items()}, consensus=consensus)
        if refine_top:
            output.info["candidate_refine"] = {**refine_info, "refined": [names[i] for i in refine_info["indices"]]}
            output.timings = {"refine_candidates": t_refine}
        return output

    def refine_candidates(self, Ts: np.ndarray, scores: dict, top: int, view, ref_enc: ReferenceEncoding,
                          pts_c_q: torch.Tensor, matches: dict, cache: dict | None = None
                          ) -> tuple[np.ndarray, dict, dict]:
        """Point-to-plane ICP (``regtool.refine``) of the best candidates, in two steps: the
        ``top`` best by scores["total"] that differ from every better one by more than
        REFINE_DISTINCT_DEG or REFINE_DISTINCT_REL x the reference extent, at ICP's coarse levels
        (CANDIDATE_REFINE_LEVELS, CANDIDATE_REFINE_ITERATIONS); then the best candidate after that
        at its fine level (PICK_REFINE_LEVELS, PICK_REFINE_ITERATIONS). A refined pose replaces its
        candidate (pose and every score) where its selection score is at least the candidate's, as
        ``RefineOptions.verify`` decides for one pose. Ts (K, 4, 4), scores {name: (K,)} -> (new
        Ts, new scores: copies, the inputs are left as they were; info {indices, kept: per
        candidate refined coarsely, fine_kept}). ``cache``: a dict kept between calls on one
        query's candidates: a pose refined at the same levels and iterations before is not refined
        again (ICP and the scores are functions of the pose alone)."""
        from regtool.geometry.se3 import rotation_error_deg

        extent = float(ref_enc.view.extent)
        chosen = []
        for i in np.argsort(-scores["total"], kind="stable"):
            if len(chosen) == top:
                break
            if all(rotation_error_deg(Ts[i][:3, :3], Ts[j][:3, :3]) > REFINE_DISTINCT_DEG
                   or np.linalg.norm(Ts[i][:3, 3] - Ts[j][:3, 3]) > REFINE_DISTINCT_REL * extent for j in chosen):
                chosen.append(int(i))
        Ts, scores = Ts.copy(), {k: np.array(v, copy=True) for k, v in scores.items()}
        cache = {} if cache is None else cache
        kept = self._replace_if_better(Ts, scores, chosen, CANDIDATE_REFINE_LEVELS, CANDIDATE_REFINE_ITERATIONS,
                                       view, ref_enc, pts_c_q, matches, cache)
        best = int(np.argmax(scores["total"]))
        fine_kept = self._replace_if_better(Ts, scores, [best], PICK_REFINE_LEVELS, PICK_REFINE_ITERATIONS,
                                            view, ref_enc, pts_c_q, matches, cache)
        return Ts, scores, {"indices": chosen, "kept": kept, "fine_kept": fine_kept[0]}

    def _replace_if_better(self, Ts, scores, indices, levels, iterations: int, view, ref_enc, pts_c_q, matches,
                           cache: dict) -> list:
        """In place: each candidate of ``indices`` refined at ``levels`` (``iterations`` ICP
        iterations each) replaces Ts[i] and its scores where its total is >= the candidate's -> per
        index, whether it did. ``cache`` {(levels, iterations, pose bytes): (refined pose, its
        scores)} is read and filled."""
        from regtool.refine import refine_poses

        keys = [(levels, iterations, Ts[i].tobytes()) for i in indices]
        todo = [n for n, key in enumerate(keys) if key not in cache]
        if todo:
            poses = Ts[[indices[n] for n in todo]]
            refined, _ = refine_poses(view, ref_enc.view, poses, "point_to_plane", verify=False, levels=levels,
                                      max_iterations=iterations)
            new = self.selection_scores(refined, view, ref_enc, pts_c_q, matches)
            for m, n in enumerate(todo):
                cache[keys[n]] = (refined[m], {k: v[m] for k, v in new.items()})
        kept = []
        for key, i in zip(keys, indices):
            pose, new = cache[key]
            kept.append(bool(new["total"] >= scores["total"][i]))
            if kept[-1]:
                Ts[i] = pose
                for k in scores:
                    scores[k][i] = new[k]
        return kept

    def _refine_single(self, output: BackendOutput, view, ref_enc: ReferenceEncoding) -> BackendOutput:
        """The one candidate's verifier-checked point-to-plane refinement (``regtool.refine``)."""
        from regtool.refine import refine_pose

        t0 = perf_counter()
        T, info = refine_pose(view, ref_enc.view, output.transformation, "point_to_plane")
        output.transformation = T
        output.info["candidate_refine"] = {"indices": [0], "kept": [bool(info.get("kept", False))],
                                           "refined": ["learned_0"]}
        output.timings = {"refine_candidates": perf_counter() - t0}
        return output

    def _learned_poses(self, b, out) -> np.ndarray:
        """(K, 4, 4) float64 learned candidates of query b: the coarse stage's distinct
        hypotheses, or the fine stage's one pose."""
        if "fine_match" in out:
            return _pose(out["T"][b])[None]
        return np.stack([_pose(T) for T in out["coarse_candidates"][b]])

    def selection_scores(self, Ts: np.ndarray, view, ref_enc: ReferenceEncoding, pts_c_q: torch.Tensor,
                         matches: dict) -> dict:
        """Ts (K, 4, 4) candidate T_ref_from_query poses of one query (PreparedView ``view``, coarse
        points pts_c_q (1, N, 3) with the model's best matches ``matches`` {match_idx, weight: (1, N)})
        -> dict of (K,) arrays: verifier (the render-and-compare selection score of
        ``regtool.verify``: both views' points seen by the other camera, depth consistency,
        free-space violations, silhouette, colour), probability (the verifier's calibrated
        P(MSSD < 0.1 d) of each pose, from its confidence_score), fitness and coverage
        (two of the verifier's terms, 3-D neighbours at score_rel x the reference extent),
        agreement (the weighted fraction of the model's coarse best matches that the pose maps
        within the model's inlier distance of each other) and total = verifier +
        SELECT_AGREEMENT_WEIGHT x agreement, the selection score. No ground truth."""
        from regtool.models.matcher import gather_points, score_hypotheses
        from regtool.verify import PoseVerifier, Verifier

        verifier = Verifier.load(self.verifier_path)
        tau_rel = self.score_rel if self.score is None else self.score / float(ref_enc.view.extent)
        terms = PoseVerifier.of_pair(view, ref_enc.view, tau_rel=tau_rel, max_points=SELECT_MAX_POINTS).terms(Ts)
        enc = ref_enc.encoding
        matched_r = gather_points(enc["pts_c"][:1], matches["match_idx"])
        T = torch.as_tensor(Ts, dtype=pts_c_q.dtype, device=pts_c_q.device)[None]
        agreement, _ = score_hypotheses(T, pts_c_q, matched_r, matches["weight"],
                                        self.config.inlier_rel * enc["radius"][:1])
        confidence_score = verifier.confidence_scorer(terms)
        scores = {"verifier": verifier.scorer(terms), "confidence_score": confidence_score,
                  "probability": verifier.probability(confidence_score),
                  "fitness": terms["fitness"], "coverage": terms["coverage"],
                  "agreement": agreement[0].double().cpu().numpy()}
        scores["total"] = scores["verifier"] + SELECT_AGREEMENT_WEIGHT * scores["agreement"]
        return scores

    def _output(self, b, out, view, inp, ref_enc, pick=0) -> BackendOutput:
        """BackendOutput of learned candidate ``pick`` of query b (the fine pose for fine models)."""
        stage = "f" if "fine_match" in out else "c"
        match = out["fine_match" if stage == "f" else "coarse_match"]
        q_idx, r_idx = inp[f"idx_{stage}"].numpy(), ref_enc.inputs[f"idx_{stage}"].numpy()
        if stage == "f":
            T, inl, confidence = _pose(out["T"][b]), match["inliers"][b].cpu().numpy(), float(out["confidence"][b])
        else:
            T = _pose(out["coarse_candidates"][b, pick])
            inl = out["coarse_candidate_inliers"][b, pick].cpu().numpy()
            confidence = float(out["coarse_candidate_scores"][b, pick])
        pairs = np.stack([np.nonzero(inl)[0], match["match_idx"][b].cpu().numpy()[inl]], axis=1).astype(np.int64)
        info = {"n_coarse": self.config.n_coarse, "n_fine": self.config.n_fine if stage == "f" else 0,
                "n_hypotheses": int(self.config.n_hypotheses),
                "T_coarse": _pose(out["T_coarse"][b]).tolist(),
                "coarse_inlier_score": float(out["confidence"][b]), "learned_candidate": int(pick)}
        return BackendOutput(transformation=T, query_points=view.points[q_idx],
                             ref_points=ref_enc.view.points[r_idx], correspondences=pairs,
                             confidence=confidence, info=info)

    def register_many(self, queries: list, ref_enc: ReferenceEncoding, seed: int = 0,
                      batch_size: int = 8, threshold: float | None = None) -> list:
        """Observations (or PreparedViews) of several queries against one encoded reference ->
        list of RegistrationResult, computed in batches of ``batch_size``; each verified as
        ``regtool.register`` does (info["verification"], calibrated confidence)."""
        from regtool.result import RegistrationResult
        from regtool.verify import FITNESS_THRESHOLD_REL, Verifier, evaluate_fit, verify_pose

        verifier = Verifier.load(self.verifier_path)
        results = []
        for start in range(0, len(queries), batch_size):
            t0 = perf_counter()
            views = [self._query_view(q, ref_enc.view) for q in queries[start:start + batch_size]]
            t_pre = (perf_counter() - t0) / len(views)
            outs = self.estimate_many(views, ref_enc, seed)
            for view, o in zip(views, outs):
                thr = threshold or FITNESS_THRESHOLD_REL * ref_enc.view.extent
                fitness, rmse = evaluate_fit(view, ref_enc.view, o.transformation, thr)
                t1 = perf_counter()
                probability, terms = verify_pose(view, ref_enc.view, o.transformation, verifier, o.info.get("consensus"))
                timings = {"preprocess": t_pre, **o.timings, "verify": perf_counter() - t1}
                timings["total"] = sum(timings.values())
                results.append(RegistrationResult(
                    transformation=o.transformation, method="cvsi", fitness=fitness, inlier_rmse=rmse,
                    correspondences=o.correspondences, query_points=o.query_points, ref_points=o.ref_points,
                    confidence=float(np.clip(probability, 0, 1)), timings=timings,
                    info={**o.info, "verification": terms, "backend_confidence": float(np.clip(o.confidence, 0, 1)),
                          "fitness_threshold": float(thr), "ref_extent": float(ref_enc.view.extent)}))
        return results


def _pose(T: torch.Tensor) -> np.ndarray:
    """A (4, 4) torch pose -> float64 numpy with an exact last row."""
    T = T.double().cpu().numpy()
    T[3] = [0, 0, 0, 1]
    return T


@register_backend("cvsi")
class CVSIBackend(Backend):
    """The learned coarse-to-fine CVSI registration (see the module docstring)."""

    needs_image = True

    @dataclass
    class Options:
        weights: str | None = None     # a NAMED_WEIGHTS name ("b0") or a checkpoint path; None: the
                                       # default (DEFAULT_WEIGHTS_NAME); a name brings its own verifier
        device: str = "cpu"            # "cpu" | "cuda"
        pool: str | list | None = ("vfm_fpfh", "ppf")  # training-free backend(s) whose poses join the
                                                       # selection; None: learned only
        verify: int = 32               # distinct learned hypotheses in the selection (1: the model's pick)
        score_rel: float = 0.03        # the verifier's depth tolerance (and fitness / coverage
                                       # distance), x the reference extent
        score: float | None = None     # the same in metres (wins over score_rel; regtool.scales)
        verifier: str | None = None    # verifier JSON; None: the shipped regtool/weights/verifier.json
        stop_above: float | None = STOP_ABOVE   # the pool runs only when the learned candidates' own
                                       # (refined) pick's calibrated probability is below this (None: always)
        workers: int | None = None     # pool members run on this many threads (None: the cores, at most the pool)
        num_threads: int | None = 1    # torch intra-op threads (None: torch's own; regtool._threads)
        refine_top: int = REFINE_TOP   # best distinct candidates given a verifier-checked point-to-plane
                                       # ICP before the final pick (0: none; CVSIRegistrar.refine_candidates)

        def __post_init__(self):
            from regtool._threads import check_thread_count

            from regtool.scales import check_metric_options

            check_metric_options(self, ("score",))
            check_thread_count(self.workers, "workers")
            check_thread_count(self.num_threads, "num_threads")
            if self.stop_above is not None and not (isinstance(self.stop_above, (int, float))
                                                    and 0 <= self.stop_above <= 1):
                raise InputError(f"stop_above: expected None or a probability in [0, 1], got {self.stop_above!r}")
            names = [] if self.pool is None else [self.pool] if isinstance(self.pool, str) else self.pool
            if not isinstance(names, (list, tuple)) or any(n not in POOL_BACKENDS for n in names) \
                    or len(set(names)) != len(names):
                raise InputError(f"pool: expected None, one of {POOL_BACKENDS} or a list of distinct ones, "
                                 f"got {self.pool!r}")
            self.pool = tuple(names)

    def __init__(self, options):
        from regtool.backends.registry import get_backend

        super().__init__(options)
        self.registrar = CVSIRegistrar(options.weights, options.device, options.verify, options.score_rel,
                                       options.verifier, options.score, options.refine_top)
        self.pool_backends = {name: get_backend(name, {}) for name in options.pool}   # loaded now, once

    def reference_encoding(self, ref, seed: int) -> tuple[ReferenceEncoding, bool]:
        """(the model's encoding of the reference PreparedView ``ref``, whether it was computed
        now). A regtool.Reference's view keeps it for later queries (regtool.reference)."""
        from regtool.reference import reference_cached

        built = []

        def build():
            built.append(True)
            return self.registrar.encode_reference(ref, seed)

        key = ("cvsi_encoding", id(self.registrar.model), str(self.options.weights), str(self.registrar.device),
               int(seed), self.options.num_threads)
        return reference_cached(ref, key, build), bool(built)

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        """The model's candidates; the pool members too (concurrently, ``workers`` threads) when
        ``stop_above`` is None, or else when the learned candidates' own (refined) pick has a
        calibrated probability below it; the verifier's selection over all of them."""
        from concurrent.futures import ThreadPoolExecutor

        from regtool._threads import available_cores, torch_threads

        opts = self.options
        workers = min(opts.workers or available_cores(), max(1, len(self.pool_backends)))
        with ThreadPoolExecutor(max_workers=workers) as executor, torch_threads(opts.num_threads):
            ref_enc, fresh = self.reference_encoding(ref, seed)
            if not fresh:   # encoded for an earlier query: no reference time in this one's stages
                ref_enc = ReferenceEncoding(ref_enc.view, ref_enc.inputs, ref_enc.encoding, ref_enc.seed, {})
            t0 = perf_counter()
            early = opts.stop_above is not None and self.pool_backends
            futures = {} if early else self._start_pool(executor, query, ref, seed)
            state = self.registrar.forward_many([query], ref_enc, seed)
            out = self.registrar.select(state, 0) if early else None
            p_learned = _pick_probability(out)
            stopped = early and p_learned is not None and p_learned >= opts.stop_above
            if early and not stopped:
                futures = self._start_pool(executor, query, ref, seed)
            t1 = perf_counter()
            pool, pool_t = self._collect_pool(futures)
            t_pool = perf_counter() - t1
            if not stopped:
                learned, out = out, self.registrar.select(state, 0, pool)
                if learned is None:
                    p_learned = _best_learned_probability(out)
                else:   # the learned-only selection ran first: its time is this pair's too
                    for stage in ("select", "refine_candidates"):
                        if stage in learned.timings:
                            out.timings[stage] = out.timings.get(stage, 0.0) + learned.timings[stage]
        if self.pool_backends:
            out.timings.update(pool=t_pool, **pool_t)
            out.info.update(pool_run=not stopped, p_learned=p_learned)
        out.timings["model_and_pool"] = perf_counter() - t0
        return out

    def _start_pool(self, executor, query, ref, seed: int) -> dict:
        """name -> Future of (BackendOutput or None when it failed, seconds)."""
        from regtool.backends.registry import BackendFailure

        def run(backend):
            t0 = perf_counter()
            try:
                return backend.estimate(query, ref, seed), perf_counter() - t0
            except BackendFailure:
                return None, perf_counter() - t0

        return {name: executor.submit(run, backend) for name, backend in self.pool_backends.items()}

    @staticmethod
    def _collect_pool(futures: dict) -> tuple[dict, dict]:
        """-> ({name: BackendOutput} of the members that found a pose, in pool order;
        {f"pool_{name}": seconds})."""
        pool, timings = {}, {}
        for name, future in futures.items():
            output, seconds = future.result()
            timings[f"pool_{name}"] = seconds
            if output is not None:
                pool[name] = output
        return pool, timings


def _pick_probability(output) -> float | None:
    """The calibrated probability of a selection's pick given its rivals (``output.confidence``
    of CVSIRegistrar._select), None when there was no selection (a single candidate)."""
    if output is None or "consensus" not in output.info:
        return None
    return float(output.confidence)


def _best_learned_probability(output) -> float | None:
    """The verifier's calibrated probability of the best learned candidate in a selection (no
    consensus), None when there was no selection (a single candidate)."""
    if "selection_scores" not in output.info:
        return None
    scores = output.info["selection_scores"]
    n = sum(name.startswith("learned_") for name in output.info["selection_candidates"])
    return float(scores["probability"][int(np.argmax(scores["total"][:n]))])


def _pool_output(pooled: BackendOutput, learned: BackendOutput) -> BackendOutput:
    """A pool backend's pose, points and correspondences, with the best learned candidate's info
    (its pose as T_learned) and the pool backend's own info prefixed "pool_"."""
    info = {**learned.info, **{f"pool_{k}": v for k, v in pooled.info.items() if k != "failure"},
            "T_learned": learned.transformation.tolist()}
    return BackendOutput(pooled.transformation, pooled.query_points, pooled.ref_points, pooled.correspondences,
                         pooled.confidence, info=info)
