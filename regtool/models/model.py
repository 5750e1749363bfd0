"""The CVSI registration model: backbone tokens -> CVSI -> coarse GeoTransformer stage ->
hypotheses -> fine stage -> weighted SVD. Plus checkpoints that rebuild the model alone.

Inputs (a ``batch`` dict of tensors; B pairs, metres, camera frames):
    crop_q, crop_r      (B, 3, S, S) masked crops, RGB in [0, 1]   (or tokens_q / tokens_r:
                        (B, C, h, w) precomputed backbone tokens; the backbone is frozen)
    pts_c_q, pts_c_r    (B, N_c, 3) coarse points, each in its own camera frame
    uv_c_q, uv_c_r      (B, N_c, 2) their crop pixels (u, v)
    pts_f_q, pts_f_r    (B, N_f, 3) fine points;  uv_f_q, uv_f_r (B, N_f, 2)
    T_fine_init         optional (B, 4, 4): TRAINING ONLY, the fine stage's initial pose (ground
                        truth perturbed by coarse-size errors); absent at inference, where the
                        coarse pose seeds the fine stage.
Outputs: see ``CVSIRegistrationModel.forward``.
"""
from __future__ import annotations

from pathlib import Path
from time import perf_counter

import torch
from torch import nn

from regtool.errors import InputError
from regtool.geometry.frames import global_reference_frame, knn_indices, lrf_neighbourhood, mean_spacing, to_frame
from regtool.models.config import ModelConfig
from regtool.models.crops import sample_point_features, sampled_token_mask
from regtool.models.cvsi import CVSI
from regtool.models.geo_transformer import GeometricStructureEmbedding, GeoTransformerBlock, all_pairs_index
from regtool.models.heads import StageHeads, mlp
from regtool.models.matcher import coarse_pose, dual_softmax_scores, fine_pose, transform

CHECKPOINT_FORMAT = "regtool-cvsi-v1"


class StageEncoder(nn.Module):
    """One stage's point encoder and decoder (coarse: GRF positions; fine: LRF + mini-PointNet).

    encode_geometry(points (B, N, 3) in a pose-invariant frame, GRF units) -> dict of pair_idx
    (B, N, K), pair_emb (B, N, K, C), pos (B, N, C) position features.
    decode(sem_q (B, Nq, C_sem), sem_r, geo_q, geo_r) -> list over blocks of dicts with
    logits (B, Nq + 1, Nr + 1), overlap_logit_q (B, Nq), overlap_logit_r (B, Nr), rac_q, rac_r.
    """

    def __init__(self, cfg: ModelConfig, fine: bool):
        super().__init__()
        d = cfg.dim
        self.fine = fine
        self.knn = cfg.fine_knn if fine else cfg.coarse_knn
        self.lrf_k = cfg.lrf_k
        self.sem_proj = nn.Linear(cfg.cvsi_dim, d)
        self.geo_embed = GeometricStructureEmbedding(cfg.geo_dim, cfg.sigma_d_grf, cfg.sigma_a_deg, cfg.angle_k)
        if fine:
            self.lrf_net = mlp([3, d // 2, d])            # mini-PointNet on LRF neighbourhoods
            self.pos_net = mlp([3, d // 2, d])            # mini-PointNet on aligned positions
            self.pos_fuse = nn.Linear(3 * d, d)           # [lrf, point, global max] -> d
        else:
            self.pos_net = mlp([3, d // 2, d])
        self.bg_token = nn.Parameter(torch.zeros(d))
        nn.init.normal_(self.bg_token, std=0.02)
        self.blocks = nn.ModuleList(GeoTransformerBlock(d, cfg.heads, cfg.ffn_mult, cfg.geo_dim)
                                    for _ in range(cfg.fine_decoder_depth if fine else cfg.decoder_depth))
        self.heads = StageHeads(d, cfg.temperature, cfg.use_ragc)

    def encode_geometry(self, points: torch.Tensor) -> dict:
        B, N, _ = points.shape
        if self.knn and self.knn < N:
            pair_idx = knn_indices(points, self.knn)
        else:
            pair_idx = all_pairs_index(B, N, points.device)
        geo = {"pair_idx": pair_idx, "pair_emb": self.geo_embed(points, pair_idx)}
        if self.fine:
            lrf_idx = knn_indices(points, self.lrf_k + 1)[:, :, 1:]
            local = lrf_neighbourhood(points, lrf_idx, torch.ones(B, device=points.device, dtype=points.dtype))
            f_lrf = self.lrf_net(local * 10.0).amax(dim=2)          # local offsets are ~0.05-0.2 units
            f_pos = self.pos_net(points)
            f_glob = f_pos.amax(dim=1, keepdim=True).expand_as(f_pos)
            geo["pos"] = self.pos_fuse(torch.cat([f_lrf, f_pos, f_glob], dim=-1))
        else:
            geo["pos"] = self.pos_net(points)
        return geo

    def _tokens(self, sem, geo):
        x = self.sem_proj(sem) + geo["pos"]
        bg = self.bg_token.expand(x.shape[0], 1, -1)
        return torch.cat([x, bg], dim=1)

    def decode(self, sem_q, sem_r, geo_q, geo_r) -> list[dict]:
        x_q, x_r = self._tokens(sem_q, geo_q), self._tokens(sem_r, geo_r)
        outs = []
        for block in self.blocks:
            x_q, x_r = block(x_q, x_r, (geo_q["pair_idx"], geo_q["pair_emb"]),
                             (geo_r["pair_idx"], geo_r["pair_emb"]))
            h_q, h_r = self.heads(x_q), self.heads(x_r)
            outs.append({"logits": self.heads.correlation_logits(h_q["match"], h_r["match"]),
                         "overlap_logit_q": h_q["overlap_logit"], "overlap_logit_r": h_r["overlap_logit"],
                         "rac_q": h_q["rac"], "rac_r": h_r["rac"]})
        return outs


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class CVSIRegistrationModel(nn.Module):
    """Coarse-to-fine CVSI + GeoTransformer registration network (see the module docstring).

    The frozen backbone is held OUTSIDE the module's parameters and state dict (it is rebuilt
    from ``config.backbone`` / ``config.backbone_weights``), so checkpoints hold only what trains.
    """

    def __init__(self, config: ModelConfig, backbone: nn.Module | None = None):
        super().__init__()
        self._backbone = [backbone]   # a list: not registered as a submodule
        self.config = config
        if config.backbone_dim is None:
            config = config.replace(backbone_dim=int(self.backbone.out_dim))
        self.config = config
        cfg = config
        self.cvsi = CVSI(cfg.backbone_dim, cfg.cvsi_dim, cfg.cvsi_blocks, cfg.cvsi_heads, cfg.cvsi_ffn_mult,
                         shared=cfg.cvsi_shared, enabled=cfg.use_cvsi, gate_init=cfg.cvsi_gate_init,
                         input_norm=cfg.cvsi_input_norm)
        self.coarse = StageEncoder(cfg, fine=False)
        self.fine = StageEncoder(cfg, fine=True) if cfg.use_fine else None

    # ------------------------------------------------------------------ backbone
    @property
    def backbone(self) -> nn.Module:
        if self._backbone[0] is None:
            from regtool.models.backbone import get_backbone

            self._backbone[0] = get_backbone(self.config.backbone, self.config.backbone_weights)
        return self._backbone[0]

    def image_tokens(self, crops: torch.Tensor) -> torch.Tensor:
        """crops (B, 3, S, S) in [0, 1] -> backbone tokens (B, C, h, w) (frozen, no grad)."""
        backbone = self.backbone
        if next(backbone.parameters()).device != crops.device:
            backbone.to(crops.device)
        return backbone(crops)

    # ------------------------------------------------------------------ encodings
    def _view_tokens(self, batch: dict, side: str) -> torch.Tensor:
        if f"tokens_{side}" in batch:
            return batch[f"tokens_{side}"]
        return self.image_tokens(batch[f"crop_{side}"])

    def encode_reference(self, batch: dict) -> dict:
        """The query-independent part of the reference: tokens, projected tokens, GRF, coarse and
        fine geometric encodings. batch needs crop_r (or tokens_r), pts_c_r, uv_c_r, pts_f_r, uv_f_r.
        Compute once per reference and reuse it for many queries (``forward_query``)."""
        t0 = perf_counter()
        tokens = self._view_tokens(batch, "r")
        _sync(tokens.device)
        t1 = perf_counter()
        pts_c = batch["pts_c_r"]
        centre, axes, radius = global_reference_frame(pts_c)
        enc = {"tokens": tokens, "x": self.cvsi.project(tokens.flatten(2).transpose(1, 2)),
               "grf_centre": centre, "grf_axes": axes, "radius": radius,
               "pts_c": pts_c, "uv_c": batch["uv_c_r"],
               "geo_c": self.coarse.encode_geometry(to_frame(pts_c, centre, axes, radius))}
        if self.fine is not None:
            pts_f = batch["pts_f_r"]
            enc.update(pts_f=pts_f, uv_f=batch["uv_f_r"], spacing_f=mean_spacing(pts_f),
                       geo_f=self.fine.encode_geometry(to_frame(pts_f, centre, axes, radius)))
        _sync(tokens.device)
        enc["timings"] = {"backbone_ref": t1 - t0, "encode_ref": perf_counter() - t1}
        return enc

    @staticmethod
    def expand_reference(enc: dict, batch_size: int) -> dict:
        """A reference encoding of batch 1 -> the same encoding viewed for ``batch_size`` queries."""
        def expand(v):
            if isinstance(v, torch.Tensor):
                return v.expand(batch_size, *v.shape[1:])
            if isinstance(v, dict) and v is not enc.get("timings"):
                return {k: expand(x) for k, x in v.items()}
            return v
        return {k: expand(v) for k, v in enc.items()}

    # ------------------------------------------------------------------ forward
    def forward(self, batch: dict, compute_poses: bool = True, seed: int = 0) -> dict:
        """Training and inference step. batch: see the module docstring. Returns a dict:

        coarse / fine: list over decoder blocks of {logits (B, N+1, N+1) correlation logits
            BEFORE the dual softmax and overlap product, overlap_logit_q (B, N), overlap_logit_r,
            rac_q (B, N, 3), rac_r (RAGC predictions, None when disabled)}
        tokens_q, tokens_r (B, M, C) backbone tokens (IVSP teacher); cvsi_q, cvsi_r (B, M, d)
            tokens after CVSI (IVSP student)
        T_fine_init (B, 4, 4): the pose that moved the fine query points
        with compute_poses: T_coarse, T (final) (B, 4, 4) T_ref_from_query, confidence (B,),
            coarse_match / fine_match dicts (match_idx, weight, inliers), timings (s per stage).
        """
        ref = self.encode_reference(batch)
        return self.forward_query(batch, ref, compute_poses=compute_poses, seed=seed)

    def query_geometry(self, pts_c_q: torch.Tensor, radius: torch.Tensor) -> dict:
        """pts_c_q (B, N_c, 3) query points (metres, camera frame), radius (B,) the reference's
        GRF radius -> the coarse stage's ``encode_geometry`` of the points in the query's own GRF
        at the reference's scale."""
        c_q, axes_q, _ = global_reference_frame(pts_c_q)
        return self.coarse.encode_geometry(to_frame(pts_c_q, c_q, axes_q, radius))

    def forward_query(self, batch: dict, ref: dict, compute_poses: bool = True, seed: int = 0,
                      n_candidates: int = 1, geo_c_q: dict | None = None) -> dict:
        """The per-query part of ``forward``, against a (possibly expanded) reference encoding.
        batch needs crop_q (or tokens_q), pts_c_q, uv_c_q, pts_f_q, uv_f_q [, T_fine_init];
        ``geo_c_q``: ``query_geometry(pts_c_q, ref["radius"])`` where it was computed already.
        With compute_poses, out["coarse_candidates"] (B, K, 4, 4) holds the ``n_candidates``
        distinct best coarse hypotheses (``matcher.coarse_pose``), out["T_coarse"] the first."""
        cfg = self.config
        timings = dict(ref.get("timings", {}))
        t = perf_counter()

        def lap(name):
            nonlocal t
            _sync(ref["radius"].device)
            now = perf_counter()
            timings[name] = timings.get(name, 0.0) + now - t
            t = now

        tokens_q = self._view_tokens(batch, "q")
        B = tokens_q.shape[0]
        if ref["x"].shape[0] != B:
            if ref["x"].shape[0] != 1:
                raise InputError(f"batch: reference encoding has batch {ref['x'].shape[0]}, queries {B}")
            ref = self.expand_reference(ref, B)
        lap("backbone")
        h, w = tokens_q.shape[-2:]
        tq_seq = tokens_q.flatten(2).transpose(1, 2)
        x0_q = self.cvsi.project(tq_seq)
        x_q, x_r = self.cvsi.interact(x0_q, ref["x"])
        grid_q = x_q.transpose(1, 2).reshape(B, -1, h, w)
        grid_r = x_r.transpose(1, 2).reshape(B, -1, *ref["tokens"].shape[-2:])
        crop = cfg.crop_size
        lap("cvsi")

        pts_c_q = batch["pts_c_q"]
        if geo_c_q is None:
            geo_c_q = self.query_geometry(pts_c_q, ref["radius"])
        sem_c_q = sample_point_features(grid_q, batch["uv_c_q"], crop)
        sem_c_r = sample_point_features(grid_r, ref["uv_c"], crop)
        coarse_out = self.coarse.decode(sem_c_q, sem_c_r, geo_c_q, ref["geo_c"])
        lap("decoder")

        out = {"coarse": coarse_out, "tokens_q": tq_seq, "tokens_r": ref["tokens"].flatten(2).transpose(1, 2),
               "cvsi_in_q": x0_q, "cvsi_in_r": ref["x"], "cvsi_q": x_q, "cvsi_r": x_r,
               "radius_ref": ref["radius"], "grf_axes_ref": ref["grf_axes"]}
        if self.training:
            out.update(self._ivsp_outputs(batch, ref, x0_q, x_q, x_r, (h, w)))
        last = coarse_out[-1]
        need_coarse_pose = compute_poses or (self.fine is not None and "T_fine_init" not in batch)
        if need_coarse_pose:
            with torch.no_grad():
                scores = self._scores(last)
                cp = coarse_pose(scores.detach(), pts_c_q, ref["pts_c"], cfg.inlier_rel * ref["radius"],
                                 cfg.n_triplets, cfg.n_hypotheses, seed, n_candidates)
            out.update(T_coarse=cp["T"], confidence=cp["confidence"], coarse_candidates=cp["candidates"],
                       coarse_candidate_scores=cp["candidate_scores"], coarse_candidate_inliers=cp["candidate_inliers"],
                       coarse_match={k: cp[k] for k in ("match_idx", "weight", "inliers")})
            lap("hypotheses")

        T = out.get("T_coarse")
        if self.fine is not None:
            T_init = batch["T_fine_init"] if "T_fine_init" in batch else out["T_coarse"]
            T_init = T_init.to(pts_c_q.dtype)
            pts_f_q = transform(T_init, batch["pts_f_q"])
            geo_f_q = self.fine.encode_geometry(to_frame(pts_f_q, ref["grf_centre"], ref["grf_axes"], ref["radius"]))
            sem_f_q = sample_point_features(grid_q, batch["uv_f_q"], crop)
            sem_f_r = sample_point_features(grid_r, ref["uv_f"], crop)
            fine_out = self.fine.decode(sem_f_q, sem_f_r, geo_f_q, ref["geo_f"])
            out.update(fine=fine_out, T_fine_init=T_init)
            if compute_poses:
                with torch.no_grad():
                    threshold = torch.maximum(cfg.fine_inlier_rel * ref["radius"],
                                              cfg.fine_inlier_spacing * ref["spacing_f"])
                    fp = fine_pose(self._scores(fine_out[-1]).detach(), pts_f_q, ref["pts_f"],
                                   threshold, cfg.fine_svd_iters)
                T = fp["T_delta"] @ T_init
                out["fine_match"] = {k: fp[k] for k in ("match_idx", "weight", "inliers")}
            lap("fine")
        if compute_poses:
            out["T"] = T
        out["timings"] = timings
        return out

    def _ivsp_outputs(self, batch: dict, ref: dict, x0_q, x_q, x_r, grid_q) -> dict:
        """Training only: the object tokens of each view (``token_fg_q/r`` (B, M) bool, the cells
        that the view's points sample) and IVSP's student tokens ``ivsp_student_q/r`` (B, M, d):
        with ``ivsp_detach_input`` the blocks re-run on the DETACHED projection, so IVSP's
        gradient trains the CVSI blocks only and never the projection B0 shares."""
        cfg = self.config
        grid_r = ref["tokens"].shape[-2:]
        with_fine = self.fine is not None
        uv_q = [batch["uv_c_q"]] + ([batch["uv_f_q"]] if with_fine else [])
        uv_r = [ref["uv_c"]] + ([ref["uv_f"]] if with_fine else [])
        out = {"token_fg_q": sampled_token_mask(torch.cat(uv_q, dim=1), grid_q, cfg.crop_size),
               "token_fg_r": sampled_token_mask(torch.cat(uv_r, dim=1), grid_r, cfg.crop_size)}
        if cfg.use_ivsp and cfg.ivsp_detach_input and len(self.cvsi.blocks_q):
            out["ivsp_student_q"], out["ivsp_student_r"] = self.cvsi.interact(x0_q.detach(), ref["x"].detach())
        else:
            out["ivsp_student_q"], out["ivsp_student_r"] = x_q, x_r
        return out

    def _scores(self, block_out: dict) -> torch.Tensor:
        """Overlap-aware dual-softmax correlation A (B, Nq, Nr) of one decoder block's output."""
        if self.config.use_overlap_in_correlation:
            return dual_softmax_scores(block_out["logits"], block_out["overlap_logit_q"].sigmoid(),
                                       block_out["overlap_logit_r"].sigmoid())
        return dual_softmax_scores(block_out["logits"])


# ---------------------------------------------------------------------- checkpoints

def build_model(config: ModelConfig | str = "default", backbone: nn.Module | None = None) -> CVSIRegistrationModel:
    """A model from a ModelConfig or a preset name ("default", "tiny", "paper")."""
    if isinstance(config, str):
        config = ModelConfig.preset(config)
    return CVSIRegistrationModel(config, backbone)


def save_checkpoint(path, model: CVSIRegistrationModel, **extra) -> Path:
    """Write {format, config, state_dict, **extra} (e.g. step, optimizer state, metrics) to path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": CHECKPOINT_FORMAT, "config": model.config.to_dict(),
               "state_dict": model.state_dict(), **extra}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def _numpy_globals() -> list:
    """What numpy arrays inside a payload (numpy's RNG state) need to unpickle: numpy's own array
    reconstructor and its numeric dtypes, nothing that can run other code."""
    import numpy as np

    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:           # numpy < 2
        from numpy.core.multiarray import _reconstruct
    dtypes = [getattr(np.dtypes, name) for name in dir(np.dtypes) if name.endswith("DType")
              and not name.startswith(("Object", "Void", "String", "Str", "Bytes"))]
    return [_reconstruct, np.ndarray, np.dtype, *dtypes]


def load_payload(path, what: str = "checkpoint") -> dict:
    """torch.load of a regtool checkpoint as DATA: ``weights_only=True`` with numpy arrays allowed,
    so a file from someone else cannot run code on load -> the payload; InputError otherwise."""
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"{what}: cannot read {str(path)!r} as a regtool checkpoint (loaded as data only, "
                         f"weights_only=True): {str(exc).splitlines()[0][:300]}") from exc


def load_checkpoint(path, device: str | torch.device = "cpu", backbone: nn.Module | None = None,
                    return_payload: bool = False):
    """Rebuild the model from a checkpoint alone -> model (eval mode) [, the full payload]."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(f"weights: checkpoint file {str(path)!r} does not exist")
    payload = load_payload(path, "weights")
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"weights: {str(path)!r} is not a regtool CVSI checkpoint ({CHECKPOINT_FORMAT})")
    model = CVSIRegistrationModel(ModelConfig.from_dict(payload["config"]), backbone)
    model.load_state_dict(payload["state_dict"])
    model.to(device).eval()
    return (model, payload) if return_payload else model
