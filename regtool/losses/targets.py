"""Training targets from ground truth, and the total loss of one model output.

Ground-truth fields a training batch carries beside the model inputs (B pairs; metres):
    T_ref_from_query      (B, 4, 4) ground truth, = T_ref_m2c @ inv(T_query_m2c)
    T_ref_from_query_sym  optional (B, S, 4, 4): every pose equivalent under the object's
                          symmetries (``symmetric_relative_poses``; the ground truth first). The
                          targets use, per pair, the one with the lowest coarse matching loss.
    visible_c_q, visible_f_q  optional (B, N) bool: the query point's pixel lies inside the
                          ground-truth VISIBLE mask of the query object (``visible_at_pixels``);
                          other query points (distractors pulled in by a dilated mask) are
                          background. visible_c_r / visible_f_r: the same for the reference.
    rac_centre (B, 3), rac_scale (B,)  RAC normalisation of the ORIGINAL unsampled reference
                          cloud (``regtool.losses.ragc.rac_normalisation``); needed for RAGC.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from regtool.losses.ivsp import effective_rank, ivsp_loss, teacher_copy_value
from regtool.losses.matching import infonce_matching_loss, overlap_wbce_loss
from regtool.losses.ragc import ragc_loss, ragc_targets
from regtool.geometry.frames import mean_spacing
from regtool.models.matcher import transform


def visible_at_pixels(pixels: np.ndarray, visible_mask: np.ndarray | None) -> np.ndarray:
    """pixels (N, 2) (u, v) image pixels, visible_mask (H, W) bool or None -> (N,) bool."""
    if visible_mask is None:
        return np.ones(len(pixels), dtype=bool)
    uv = np.rint(np.asarray(pixels)).astype(int)
    H, W = visible_mask.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    out = np.zeros(len(uv), dtype=bool)
    out[inside] = np.asarray(visible_mask, dtype=bool)[uv[inside, 1], uv[inside, 0]]
    return out


def symmetric_relative_poses(T_ref_m2c: np.ndarray, T_query_m2c: np.ndarray,
                             symmetries: np.ndarray | None) -> np.ndarray:
    """(4, 4) object-to-camera poses and (S, 4, 4) model-frame symmetries (metres; identity
    included or not) -> (S', 4, 4) T_ref @ S_k @ inv(T_query), the ground truth first."""
    T_q_inv = np.linalg.inv(T_query_m2c)
    syms = [np.eye(4)] + ([] if symmetries is None else [s for s in np.asarray(symmetries)
                                                         if not np.allclose(s, np.eye(4), atol=1e-9)])
    return np.stack([T_ref_m2c @ s @ T_q_inv for s in syms])


def match_targets(pts_q: torch.Tensor, pts_r: torch.Tensor, T_ref_from_query: torch.Tensor,
                  radius: torch.Tensor, visible_q: torch.Tensor | None = None,
                  visible_r: torch.Tensor | None = None):
    """Nearest-neighbour correspondence targets with a dustbin.

    pts_q (B, Nq, 3) query camera, pts_r (B, Nr, 3) reference camera (metres), T (B, 4, 4) ground
    truth, radius (B,) metres, visible_* (B, N) bool or None ->
    (target_q (B, Nq) int64: nearest reference point of the aligned query point if closer than
    radius and the query point is visible, else Nr (dustbin); target_r (B, Nr): nearest VISIBLE
    aligned query point within radius, else Nq)."""
    B, Nq, _ = pts_q.shape
    Nr = pts_r.shape[1]
    vq = torch.ones(B, Nq, dtype=torch.bool, device=pts_q.device) if visible_q is None else visible_q.bool()
    vr = torch.ones(B, Nr, dtype=torch.bool, device=pts_q.device) if visible_r is None else visible_r.bool()
    d = torch.cdist(transform(T_ref_from_query.to(pts_q.dtype), pts_q), pts_r)       # (B, Nq, Nr)
    d = d.masked_fill(~vq[:, :, None], math.inf).masked_fill(~vr[:, None, :], math.inf)
    dq, iq = d.min(dim=2)
    dr, ir = d.min(dim=1)
    r = radius[:, None]
    target_q = torch.where(dq < r, iq, torch.full_like(iq, Nr))
    target_r = torch.where(dr < r, ir, torch.full_like(ir, Nq))
    return target_q, target_r


def fine_init_from_gt(batch: dict, max_rot_deg: float, trans_rel: float,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Training's fine-stage initial pose: the ground truth perturbed by a rotation of a uniform
    random axis and an angle uniform in [0, max_rot_deg] about the reference points' centroid,
    plus a translation of uniform direction and length uniform in [0, trans_rel x diameter]
    (diameter ~ 2 x max distance of the coarse reference points to their centroid).
    batch: T_ref_from_query (B, 4, 4), pts_c_r (B, N, 3) -> (B, 4, 4)."""
    T_gt = batch["T_ref_from_query"].float()
    pts_r = batch["pts_c_r"].float()
    B, dev = T_gt.shape[0], T_gt.device
    axis = torch.randn(B, 3, generator=generator).to(dev)
    axis = axis / axis.norm(dim=1, keepdim=True).clamp_min(1e-9)
    angle = torch.rand(B, generator=generator).to(dev) * math.radians(max_rot_deg)
    K = torch.zeros(B, 3, 3, device=dev)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(1, 2)
    s, c = angle.sin()[:, None, None], angle.cos()[:, None, None]
    R = torch.eye(3, device=dev) + s * K + (1 - c) * (K @ K)
    centre = pts_r.mean(dim=1)
    diameter = 2 * (pts_r - centre[:, None]).norm(dim=-1).amax(dim=1)
    direction = torch.randn(B, 3, generator=generator).to(dev)
    direction = direction / direction.norm(dim=1, keepdim=True).clamp_min(1e-9)
    shift = direction * (torch.rand(B, 1, generator=generator).to(dev) * trans_rel * diameter[:, None])
    T_noise = torch.eye(4, device=dev).repeat(B, 1, 1)
    T_noise[:, :3, :3] = R
    T_noise[:, :3, 3] = centre - (R @ centre[..., None])[..., 0] + shift
    return T_noise @ T_gt


def _choose_symmetry(outputs: dict, batch: dict, cfg) -> torch.Tensor:
    """(B, 4, 4): per pair, the symmetric ground truth with the lowest last-coarse-block loss."""
    T_sym = batch.get("T_ref_from_query_sym")
    if T_sym is None or T_sym.shape[1] == 1:
        return batch["T_ref_from_query"]
    pts_q, pts_r = batch["pts_c_q"], batch["pts_c_r"]
    radius = cfg.match_radius_factor * mean_spacing(pts_r)
    logits = outputs["coarse"][-1]["logits"].detach()
    losses = []
    with torch.no_grad():
        for k in range(T_sym.shape[1]):
            tq, tr = match_targets(pts_q, pts_r, T_sym[:, k], radius, batch.get("visible_c_q"), batch.get("visible_c_r"))
            losses.append(infonce_matching_loss(logits, tq, tr, reduce=False))
    best = torch.stack(losses, dim=1).argmin(dim=1)
    return T_sym[torch.arange(len(best), device=best.device), best]


def _stage_losses(blocks: list[dict], batch: dict, stage: str, T_gt, cfg, losses: dict, grf_axes_ref=None):
    pts_q, pts_r = batch[f"pts_{stage}_q"], batch[f"pts_{stage}_r"]
    radius = cfg.match_radius_factor * mean_spacing(pts_r)
    vis_q, vis_r = batch.get(f"visible_{stage}_q"), batch.get(f"visible_{stage}_r")
    tq, tr = match_targets(pts_q, pts_r, T_gt, radius, vis_q, vis_r)
    Nq, Nr = tq.shape[1], tr.shape[1]
    name = "coarse" if stage == "c" else "fine"
    match = sum(infonce_matching_loss(b["logits"], tq, tr) for b in blocks)
    overlap = sum(overlap_wbce_loss(b["overlap_logit_q"], b["overlap_logit_r"], tq != Nr, tr != Nq) for b in blocks)
    losses[f"match_{name}"], losses[f"overlap_{name}"] = match, overlap
    with torch.no_grad():
        pred = blocks[-1]["logits"][:, :Nq].argmax(dim=2)
        pos = tq != Nr
        losses[f"stat_{name}_match_acc"] = ((pred == tq) & pos).sum() / pos.sum().clamp_min(1)
        losses[f"stat_{name}_pos_frac"] = pos.float().mean()
    if cfg.use_ragc and blocks[-1]["rac_q"] is not None and "rac_centre" in batch:
        axes = grf_axes_ref if cfg.ragc_frame == "grf" else None
        u_q, u_r = ragc_targets(pts_q, pts_r, T_gt.to(pts_q.dtype), batch["rac_centre"].to(pts_q.dtype),
                                batch["rac_scale"].to(pts_q.dtype), axes)
        mask_q = torch.ones_like(tq, dtype=torch.bool) if vis_q is None else vis_q.bool()
        mask_r = None if vis_r is None else vis_r.bool()
        losses[f"ragc_{name}"] = ragc_loss(blocks[-1]["rac_q"], blocks[-1]["rac_r"], u_q, u_r, mask_q,
                                           mask_r, cfg.ragc_beta)
        with torch.no_grad():      # the floor a constant zero prediction scores
            losses[f"stat_ragc_{name}_zero_floor"] = ragc_loss(torch.zeros_like(u_q), torch.zeros_like(u_r),
                                                               u_q, u_r, mask_q, mask_r, cfg.ragc_beta)


def token_statistics(outputs: dict) -> dict:
    """Detached diagnostics of the CVSI tokens on the views' object tokens (``token_fg_*``):
    stat_cvsi_rel_update = |x_L - x_0| / |x_0| (mean over object tokens of both views), and the
    effective rank of the object tokens before (stat_rank_in) and after (stat_rank_out) CVSI."""
    with torch.no_grad():
        rel, rank_in, rank_out = [], [], []
        for side in ("q", "r"):
            fg = outputs[f"token_fg_{side}"]
            x0, xl = outputs[f"cvsi_in_{side}"].detach(), outputs[f"cvsi_{side}"].detach()
            ratio = (xl - x0).norm(dim=-1) / x0.norm(dim=-1).clamp_min(1e-12)
            rel.append(ratio[fg].mean())
            rank_in.append(effective_rank(x0, fg))
            rank_out.append(effective_rank(xl, fg))
        return {"stat_cvsi_rel_update": torch.stack(rel).mean(), "stat_rank_in": torch.stack(rank_in).mean(),
                "stat_rank_out": torch.stack(rank_out).mean()}


def compute_losses(outputs: dict, batch: dict, config) -> dict:
    """The training objective of one model output.

    outputs: ``model(batch)``; batch: the model inputs plus the ground-truth fields of this
    module's docstring; config: the model's ModelConfig. Returns a dict of scalar tensors:
      match_coarse, overlap_coarse, match_fine, overlap_fine: InfoNCE and WBCE summed over the
        decoder blocks of each stage (matching sees the logits BEFORE the overlap product);
      ragc_coarse, ragc_fine (use_ragc and rac_* given), ivsp (use_ivsp and CVSI active);
      total = match + overlap + lambda_ragc (ragc_coarse + ragc_fine) + lambda_ivsp ivsp.
      IVSP is counted once: both stages sample the same CVSI tokens.
      stat_* entries are detached diagnostics (match accuracy, positive fraction), not in total.
    """
    cfg = config
    T_gt = _choose_symmetry(outputs, batch, cfg)
    losses: dict = {}
    axes = outputs.get("grf_axes_ref")
    _stage_losses(outputs["coarse"], batch, "c", T_gt, cfg, losses, axes)
    if outputs.get("fine") is not None:
        _stage_losses(outputs["fine"], batch, "f", T_gt, cfg, losses, axes)
    cvsi_active = cfg.use_cvsi and cfg.cvsi_blocks > 0
    fg_q = outputs.get("token_fg_q") if cfg.ivsp_foreground_only else None
    fg_r = outputs.get("token_fg_r") if cfg.ivsp_foreground_only else None
    if cfg.use_ivsp and cvsi_active:
        losses["ivsp"] = ivsp_loss(outputs["tokens_q"], outputs.get("ivsp_student_q", outputs["cvsi_q"]),
                                   outputs["tokens_r"], outputs.get("ivsp_student_r", outputs["cvsi_r"]),
                                   fg_q, fg_r, cfg.ivsp_form)
        losses["stat_ivsp_teacher_copy"] = 0.5 * (teacher_copy_value(outputs["tokens_q"], fg_q, cfg.ivsp_form)
                                                  + teacher_copy_value(outputs["tokens_r"], fg_r, cfg.ivsp_form))
    if "token_fg_q" in outputs:
        losses.update(token_statistics(outputs))
    total = sum(v for k, v in losses.items() if k.startswith(("match_", "overlap_")))
    ragc = [v for k, v in losses.items() if k.startswith("ragc_")]
    if ragc:
        total = total + cfg.lambda_ragc * sum(ragc)
    if "ivsp" in losses:
        total = total + cfg.lambda_ivsp * losses["ivsp"]
    losses["total"] = total
    return losses


def training_sample(pair, config, seed: int = 0, preprocess=None) -> dict:
    """A data.pairs.Pair -> one training sample (no batch dimension; ``collate`` a list of them):
    the model inputs of ``regtool.models.inputs`` (crop_q, pts_c_q, uv_c_q, pts_f_q, uv_f_q, the
    same for _r, idx_*) plus the ground-truth fields of this module's docstring:
    T_ref_from_query (4, 4), T_ref_from_query_sym (S, 4, 4), visible_{c,f}_q (N,) bool,
    rac_centre (3,), rac_scale (). S varies between objects: pad with ``pad_symmetries`` before
    collating pairs of different objects. Points pass the same preprocessing as inference."""
    from regtool.losses.ragc import rac_normalisation
    from regtool.models.inputs import pair_inputs, view_inputs
    from regtool.preprocess import PreprocessOptions, prepare_pair

    q_view, r_view = prepare_pair(pair.query, pair.ref, PreprocessOptions.from_any(preprocess))
    q_in, r_in = view_inputs(q_view, config, seed), view_inputs(r_view, config, seed + 7)
    sample = pair_inputs(q_in, r_in)
    sym = symmetric_relative_poses(pair.T_ref_m2c, pair.T_query_m2c, pair.symmetries)
    sample["T_ref_from_query"] = torch.tensor(sym[0], dtype=torch.float32)
    sample["T_ref_from_query_sym"] = torch.tensor(sym, dtype=torch.float32)
    for stage in ("c", "f"):
        idx = q_in[f"idx_{stage}"].numpy()
        sample[f"visible_{stage}_q"] = torch.from_numpy(visible_at_pixels(q_view.pixels[idx], pair.query_visib_mask))
    centre, scale = rac_normalisation(r_view.points)
    sample["rac_centre"] = torch.tensor(centre, dtype=torch.float32)
    sample["rac_scale"] = torch.tensor(scale, dtype=torch.float32)
    return sample


def pad_symmetries(samples: list[dict]) -> list[dict]:
    """Pad every sample's T_ref_from_query_sym to the largest S by repeating the ground truth."""
    S = max(s["T_ref_from_query_sym"].shape[0] for s in samples)
    for s in samples:
        sym = s["T_ref_from_query_sym"]
        if sym.shape[0] < S:
            s["T_ref_from_query_sym"] = torch.cat([sym, sym[:1].expand(S - sym.shape[0], 4, 4)])
    return samples
