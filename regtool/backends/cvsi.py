"""Backend "cvsi": the learned CVSI + GeoTransformer coarse-to-fine registration model.

    res = regtool.register(q, r, method="cvsi", weights="b0", device="cpu")

Algorithm: masked crops -> frozen backbone tokens -> CVSI -> coarse decoder -> pose hypotheses
from sampled triplets -> fine decoder on denser points after coarse alignment -> weighted SVD.
This module is the model's inference: the ``verify`` best distinct coarse hypotheses (or the fine
stage's one pose) become candidates (``CVSIBackend.propose``); the selection stage
(``regtool.pipeline``) verifies, refines and picks among them and the pool members' poses.
Inference only: eval mode, ``torch.inference_mode()``, no ground truth anywhere. The model
(and its weights) load once per (weights, device). For many queries against one reference
(several instances in an image, a video), encode the reference once:

    reg = CVSIRegistrar("b0")
    ref_enc = reg.encode_reference(ref_obs)
    results = regtool.pipeline.register_encoded(reg, [q1, q2, q3], ref_enc)   # one batch, learned-only
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from time import perf_counter

import numpy as np
import torch

from regtool._threads import check_thread_count, torch_threads
from regtool.backends import named_weights
from regtool.backends.named_weights import NAMED_WEIGHTS, WEIGHTS_DIR, WITHDRAWN_WEIGHTS
from regtool.backends.registry import Backend, BackendOutput, Candidate, register_backend
from regtool.errors import InputError
from regtool.models.backbone import stage_maps_key, view_stage_maps
from regtool.models.crops import cached_crop
from regtool.models.inputs import collate, view_inputs
from regtool.models.model import CVSIRegistrationModel, load_checkpoint
from regtool.observation import Observation
from regtool.preprocess import prepare_view, view_cache, view_cached
from regtool.reference import is_cached_view

POOL_BACKENDS = ("vfm_fpfh", "fpfh_ransac", "fpfh_fgr", "ppf", "support_turns")   # backends allowed in cvsi's pool
DEFAULT_POOL = ("vfm_fpfh", "ppf", "support_turns")   # the training-free members whose poses join the learned ones
REFINE_TOP = 5       # best distinct candidates refined before the pick (regtool.pipeline.selection)
STOP_ABOVE = 0.5     # the pool is skipped where the learned pick's in-set probability is at least this


def resolve_weights(weights) -> Path:
    """weights option (None, a NAMED_WEIGHTS name or a path) -> an existing checkpoint path, or a
    clear InputError (a WITHDRAWN_WEIGHTS name: why it no longer ships and how to get it)."""
    if isinstance(weights, str) and weights in WITHDRAWN_WEIGHTS:
        raise InputError(WITHDRAWN_WEIGHTS[weights])
    if weights is None:
        default = named_weights.DEFAULT_WEIGHTS
        if default.is_file():
            return default
        raise InputError("weights: no trained CVSI weights ship with this install yet "
                         f"({default} is missing); pass weights=PATH to a CVSI checkpoint")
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


def _check_rgb(view) -> None:
    if view.rgb is None or view.pixels is None:
        raise InputError("query/ref.rgb: method 'cvsi' needs RGB-D Observations with rgb")


class CVSIRegistrar:
    """Loads a CVSI checkpoint once and turns queries into learned candidates against encoded
    references.

    model: a NAMED_WEIGHTS name, a checkpoint path or a CVSIRegistrationModel; device: "cpu" |
    "cuda"; verify: how many distinct coarse hypotheses of the model (best learned inlier scores
    first) become candidates (1: the model's own best; models with a fine stage give their one
    refined pose). Selecting among them is ``regtool.pipeline``'s work
    (``regtool.pipeline.register_encoded`` registers many queries against one encoding).
    """

    def __init__(self, model=None, device="cpu", verify: int = 32):
        if not isinstance(verify, int) or isinstance(verify, bool) or verify < 1:
            raise InputError(f"verify: expected a positive integer, got {verify!r}")
        self.verify = verify
        self.weights_name = model if isinstance(model, str) and model in NAMED_WEIGHTS else None
        self.device = resolve_device(device)
        if isinstance(model, CVSIRegistrationModel):
            self.model = model.to(self.device).eval()
        else:
            self.model = load_checkpoint(resolve_weights(model), device=self.device)
        self.config = self.model.config
        self.model.backbone.to(self.device)

    # --------------------------------------------------------------- views
    def _ref_view(self, ref):
        return prepare_view(ref, name="ref") if isinstance(ref, Observation) else ref

    def _query_view(self, query, ref_view):
        if isinstance(query, Observation):
            return prepare_view(query, ref_extent=ref_view.extent, name="query")
        return query

    def _inputs(self, view, seed):
        """The model's inputs of one view (regtool.models.inputs.view_inputs) with its backbone
        tokens (C, h, w) under "tokens" instead of the crop, and the seconds the backbone took
        (0 when its maps were already kept on the view: ``view_stage_maps``, shared with a pool
        member on the same crop)."""
        _check_rgb(view)
        t0 = perf_counter()
        tokens = self.model.backbone.fuse_stages(self.stage_maps(view))[0]
        t_backbone = perf_counter() - t0
        inputs = self.model_inputs(view, seed)      # after the backbone: a side thread may be making them
        inputs["tokens"] = tokens
        inputs.pop("crop")
        return inputs, t_backbone

    def model_inputs(self, view, seed: int) -> dict:
        """``view_inputs`` of a PreparedView (its crop, sampled points and their crop pixels), made
        once per (view, seed) and kept on the view; a new dict of those tensors (read-only) that
        the caller may add keys to."""
        _check_rgb(view)
        fine = self.model.fine is not None
        key = ("cvsi_inputs", self.config.n_coarse, self.config.n_fine if fine else 0, self.config.crop_size, int(seed))
        return dict(view_cached(view, key, lambda: view_inputs(view, self.config, seed, fine=fine,
                                                               crop=cached_crop(view, self.config.crop_size))))

    def query_geometry(self, view, radius: torch.Tensor, seed: int) -> dict:
        """The model's coarse geometric encoding of a query PreparedView's sampled points at the
        reference's GRF radius (1,) (``CVSIRegistrationModel.query_geometry``, batch 1), made once
        per (view, model, seed, radius) and kept on the view: it needs no image, so a side thread
        can build it beside the backbone. Not kept on a Reference's view (the reverse pass's
        query), which would keep one per query it meets."""
        def build():
            with torch.inference_mode():
                return self.model.query_geometry(self.model_inputs(view, seed)["pts_c"][None].to(self.device), radius)

        if is_cached_view(view):
            return build()
        return view_cached(view, ("cvsi_query_geometry", id(self.model), int(seed), float(radius[0])), build)

    def stage_maps(self, view) -> list[torch.Tensor]:
        """The backbone's stage maps of a PreparedView's crop (``view_stage_maps``: computed once
        and kept on the view)."""
        return view_stage_maps(view, self.model.backbone, self.config.backbone_weights, self.config.crop_size,
                               device=self.device)

    def has_stage_maps(self, view) -> bool:
        """Whether ``stage_maps(view)`` is kept on the view already."""
        return stage_maps_key(self.model.backbone, self.config.backbone_weights, self.config.crop_size,
                              device=self.device) in view_cache(view).keys()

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

    def forward_many(self, query_views: list, ref_enc: ReferenceEncoding, seed: int = 0) -> list[list[Candidate]]:
        """The model's forward of B queries (PreparedViews, one batch) against ``ref_enc`` -> per
        query its learned Candidates ("learned_0", ... best learned inlier score first), each
        output timed with the query's share of the model's stages (s)."""
        t0 = perf_counter()
        with torch.inference_mode():
            q_inputs, t_backbone = zip(*[self._inputs(v, seed) for v in query_views])
            batch = collate([{f"{k}_q": v for k, v in d.items() if not k.startswith("idx")} for d in q_inputs])
        batch = {k: v.to(self.device) for k, v in batch.items()}
        t_inputs = perf_counter() - t0 - sum(t_backbone)
        t_geometry = perf_counter()
        geo_c_q = self.query_geometry(query_views[0], ref_enc.encoding["radius"], seed) if len(query_views) == 1 else None
        t_geometry = perf_counter() - t_geometry
        with torch.inference_mode():
            out = self.model.forward_query(batch, ref_enc.encoding, compute_poses=True, seed=seed,
                                           n_candidates=1 if self.model.fine is not None else self.verify,
                                           geo_c_q=geo_c_q)
        B = len(query_views)
        stage_t = {k: v / B for k, v in out["timings"].items() if k in ("cvsi", "decoder", "hypotheses", "fine")}
        stage_t["decoder"] = stage_t.get("decoder", 0.0) + t_geometry / B      # the query's geometry is the decoder's
        stage_t["backbone"] = (sum(t_backbone) + ref_enc.timings.get("backbone_ref", 0.0)) / B
        stage_t["inputs"] = t_inputs / B + ref_enc.timings.get("inputs_ref", 0.0) / B
        stage_t["encode_ref"] = ref_enc.timings.get("encode_ref", 0.0) / B
        candidates = []
        for b, view in enumerate(query_views):
            outputs = [self._output(b, out, view, q_inputs[b], ref_enc, k)
                       for k in range(len(self._learned_poses(b, out)))]
            for o in outputs:
                o.timings = dict(stage_t)
            candidates.append([Candidate(o.transformation.copy(), f"learned_{k}", o) for k, o in enumerate(outputs)])
        return candidates

    def _learned_poses(self, b, out) -> np.ndarray:
        """(K, 4, 4) float64 learned candidates of query b: the coarse stage's distinct
        hypotheses, or the fine stage's one pose."""
        if "fine_match" in out:
            return _pose(out["T"][b])[None]
        return np.stack([_pose(T) for T in out["coarse_candidates"][b]])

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



def _pose(T: torch.Tensor) -> np.ndarray:
    """A (4, 4) torch pose -> float64 numpy with an exact last row."""
    T = T.double().cpu().numpy()
    T[3] = [0, 0, 0, 1]
    return T


@register_backend("cvsi")
class CVSIBackend(Backend):
    """The learned coarse-to-fine CVSI registration (see the module docstring). Its candidates are
    the model's; ``pool``, ``stop_above``, ``workers`` and ``refine_top`` shape the selection that
    ``regtool.pipeline`` runs over them and the pool members' poses."""

    needs_image = True

    @dataclass
    class Options:
        """Options of ``cvsi`` (``regtool.register(q, r, method="cvsi", **options)``).

        Attributes:
            weights: a NAMED_WEIGHTS name ("b0", the default) or a checkpoint path; None: the
                default (DEFAULT_WEIGHTS_NAME). A name brings its own verifier; a path uses the
                shipped one unless register's ``verifier=`` names the checkpoint's own. "full"
                (the paper's model) no longer ships: InputError says why and how to export it.
            device: "cpu" or "cuda".
            pool: training-free backend(s) whose poses join the selection; None: learned only.
            verify: distinct learned hypotheses that become candidates (1: the model's pick).
            stop_above: the pool runs only where the learned pick's calibrated probability
                (given its rivals) is below this; None: always.
            workers: threads for the pool members (None: the cores, at most the pool's size).
            num_threads: torch intra-op threads while the model runs (default 1; None: torch's
                own setting).
            refine_top: best distinct candidates given a verifier-checked point-to-plane ICP
                before the pick (0: none).
            reverse: where the pool runs, the model runs once more with the roles swapped (the
                reference as the query) and its candidates, inverted, join the pool's
                (``propose_reverse``); False: the model's one direction only.
        """

        weights: str | None = None
        device: str = "cpu"
        pool: str | list | None = DEFAULT_POOL
        verify: int = 32
        stop_above: float | None = STOP_ABOVE
        workers: int | None = None
        num_threads: int | None = 1
        refine_top: int = REFINE_TOP
        reverse: bool = True

        def __post_init__(self):
            check_thread_count(self.workers, "workers")
            check_thread_count(self.num_threads, "num_threads")
            if not isinstance(self.reverse, bool):
                raise InputError(f"reverse: expected True or False, got {self.reverse!r}")
            if not isinstance(self.refine_top, int) or isinstance(self.refine_top, bool) or self.refine_top < 0:
                raise InputError(f"refine_top: expected a non-negative integer, got {self.refine_top!r}")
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
        super().__init__(options)
        self.registrar = CVSIRegistrar(options.weights, options.device, options.verify)

    def reference_encoding(self, ref, seed: int) -> tuple[ReferenceEncoding, bool]:
        """(the model's encoding of the reference PreparedView ``ref``, whether it was computed
        now), kept on the view: a regtool.Reference's view keeps it for later queries
        (regtool.reference), and a query's view, encoded as the reference of the swapped pass,
        for the swapped pass against a set's other references."""
        built = []

        def build():
            built.append(True)
            return self.registrar.encode_reference(ref, seed)

        return view_cached(ref, self._encoding_key(seed), build), bool(built)

    def _encoding_key(self, seed: int) -> tuple:
        return ("cvsi_encoding", id(self.registrar.model), str(self.options.weights), str(self.registrar.device),
                int(seed), self.options.num_threads)

    def side_work(self, query, ref, seed: int):
        """What can run on another thread before ``propose(query, ref, seed)``, on a CPU, while
        the calling thread runs a backbone: where the reference is encoded now, the query's
        sampled points and backbone maps; where its encoding is kept from an earlier query, the
        query's geometric encoding. Each is kept on the query's view, where ``propose`` waits for
        it. None where the query's backbone maps are kept already (a reference set's later
        references): the calling thread has no backbone to run then. (The geometry too beside a
        fresh reference's encoding made the side thread the longer one: the selection's inputs
        come after it, docs/speed.md.) -> a () -> None, or None."""
        registrar = self.registrar
        if registrar.device.type != "cpu" or registrar.has_stage_maps(query):
            return None
        encoded = self._encoding_key(seed) in view_cache(ref).keys()

        def run():
            with torch_threads(self.options.num_threads):
                if encoded:
                    registrar.query_geometry(query, self.reference_encoding(ref, seed)[0].encoding["radius"], seed)
                else:
                    registrar.model_inputs(query, seed)
                    registrar.stage_maps(query)

        return run

    def propose(self, query, ref, seed: int) -> list[Candidate]:
        """The model's learned candidates of PreparedViews query, ref (the reference encoded once
        per Reference view; an earlier query's encoding adds no reference time to this one)."""
        with torch_threads(self.options.num_threads):
            ref_enc, fresh = self.reference_encoding(ref, seed)
            if not fresh:
                ref_enc = ReferenceEncoding(ref_enc.view, ref_enc.inputs, ref_enc.encoding, ref_enc.seed, {})
            return self.registrar.forward_many([query], ref_enc, seed)[0]

    def propose_reverse(self, query, ref, seed: int, first_index: int = 0) -> list[Candidate]:
        """The model's candidates with the roles swapped (``ref`` as the query, ``query`` encoded as
        the reference), each inverted into T_ref_from_query, its points and correspondences
        swapped back, named on from ``first_index`` ("learned_<k>": one source with the forward
        candidates) and marked ``info["reversed"]``. The model is trained with clutter and
        sensor noise on its query side only, so the swapped pass proposes differently; the
        backbone maps of both views are the ones the forward pass kept on them."""
        out = []
        for k, candidate in enumerate(self.propose(ref, query, seed)):
            T = np.linalg.inv(candidate.pose)
            o = candidate.output
            swapped = BackendOutput(T, o.ref_points, o.query_points, np.asarray(o.correspondences)[:, ::-1].copy(),
                                    o.confidence, dict(o.timings), {**o.info, "reversed": True})
            out.append(Candidate(T, f"learned_{first_index + k}", swapped))
        return out

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        """The model's own best hypothesis (learned_0), unverified: ``regtool.register`` selects
        among all of ``propose``'s candidates."""
        return self.propose(query, ref, seed)[0].output
