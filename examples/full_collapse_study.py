"""Why the paper's model (CVSI + RAGC + IVSP, ``B3_sep_l01``) collapses on real queries where b0
does not: its coarse correspondences, overlap scores and CVSI attention against b0's, what in the
real query's input differs from its training, and inference-time interventions that test the
suspects.

    for n in full_B3_sep_l01_ckpt_last full_B3_sep_l01_ckpt_best b0fix_ckpt_last abl_B0_1500_ckpt_last abl_B3_sep_l01_1500_ckpt_last; do
        python -m regtool train --export-weights training_checkpoints/$n.pt reports/fcs/$n.pt; done
    OMP_NUM_THREADS=1 python examples/full_collapse_study.py --full reports/fcs/full_B3_sep_l01_ckpt_last.pt \
        --full-verifier training_checkpoints/full_B3_sep_l01_verifier.json --seeds 0,1,2 \
        --extra b0fix=reports/fcs/b0fix_ckpt_last.pt --extra B0_1500=reports/fcs/abl_B0_1500_ckpt_last.pt \
        --extra B3_sep_l01_1500=reports/fcs/abl_B3_sep_l01_1500_ckpt_last.pt \
        --extra full_step7500=reports/fcs/full_B3_sep_l01_ckpt_best.pt --out reports/full_collapse

On the real-query pairs of the frames (``regtool.data.real_query``, protocol seed 0), each model
runs learned-only (``pool=None``, as ``regtool.register(..., method="cvsi", pool=None)`` selects)
with its own verifier, and its forward is recorded:

  coarse correspondences   A = the overlap-aware dual softmax of the last decoder block
                           (N_c x N_c); a pair (i, j) is right when the query point i, moved by
                           the ground-truth pose, lies within 0.05 d of the reference point j.
                           ``mass_right``: the share of A's mass on right pairs (the pose
                           hypotheses sample triplets in proportion to A); ``argmax_right``: the
                           share of query points whose best match is right.
  overlap                  mean predicted overlap probability of the query's coarse points that
                           truly overlap the reference (within 0.05 d of a reference point after
                           the ground-truth pose) and of those that do not.
  attention                CVSI's attention weights (recomputed from each block's inputs): for
                           the query's object tokens attending over the reference tokens (q->r)
                           and the reference's over the query's (r->q), the mean normalised
                           entropy (1: uniform), the mass on the other view's object tokens, and
                           the mass within one token of the ground-truth corresponding token.
  cvsi update              ||X~ - X|| / ||X|| over the object tokens: how much CVSI changes them.
  sem/pos                  ||sem_proj(image features)|| / ||pos(geometry)|| of the coarse
                           decoder's input tokens: how much of them is image.
  candidates               whether the model's own best hypothesis (learned_0) is right, and
                           whether any of the 32 candidates the verifier picks among is.

Interventions (the full model's CVSI at inference): ``no_q2r`` the query's block stack skipped
(its tokens stay the projection's; the reference's stack still runs), ``no_r2q`` the reference's
stack skipped, ``no_cvsi`` both skipped, ``swap`` each view through the other's stack,
``norm_q`` the query's backbone tokens affinely matched, per channel over its object tokens, to
the mean and std of rendered training queries' object tokens (b0 too). Controls: each model
with the other's verifier, the roles swapped (the rendered view as the query, the real frame as
the reference), and ``--extra`` models with b0's verifier.

Input statistics: colour inside the mask (mean and std per RGB channel, 0-255), missing depth
inside the mask, the share of mask-rim pixels without depth or off the object by a depth jump,
and token statistics (per-channel mean and std over object tokens) after the backbone and after
the token projection, against rendered training-object queries of the training protocol mix
(mild 0.5, view-pairs 0.2, challenging 0.3; ``regtool.data.pairs``, training split).

Writes OUT/full_collapse.md (the tables) and OUT/full_collapse.json (per pair, per model and
intervention). Keep OMP_NUM_THREADS=1: on the 36 pairs of data_samples/real and three seeds,
about 15 minutes on a free core (50 on a busy 2-core machine). Results and their reading:
docs/design/full_model_real_depth.md.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from regtool.backends.cvsi import CVSIRegistrar
from regtool.eval.bench import pose_errors
from regtool.eval.recalls import ar_mssd_mspd
from regtool.geometry.se3 import invert_transform
from regtool.models.crops import cached_crop, sampled_token_mask
from regtool.models.matcher import transform
from regtool.pipeline.run import register_encoded
from regtool.pipeline.selection import Verification

RIGHT_REL = 0.05          # a correspondence is right within this x the object's diameter
TRAIN_MIX = {"mild": 0.5, "view-pairs": 0.2, "challenging": 0.3}
INTERVENTIONS = ("none", "no_q2r", "no_r2q", "no_cvsi", "swap", "norm_q")


# ---------------------------------------------------------------------------- the models

@dataclass
class Recorded:
    """What one forward_query call saw: the query batch, the reference encoding, the output, and
    per CVSI block (q->r and r->q) its inputs (x, other)."""

    batch: dict
    ref: dict
    out: dict
    blocks_q: list
    blocks_r: list


def interact_variant(cvsi, variant: str):
    """CVSI.interact with an intervention: (x_q (B, M, d), x_r (B, M', d)) -> the same shapes."""
    def interact(x_q, x_r):
        for block_q, block_r in zip(cvsi.blocks_q, cvsi.blocks_r):
            if variant == "no_q2r":
                x_r = block_r(x_r, x_q)
            elif variant == "no_r2q":
                x_q = block_q(x_q, x_r)
            elif variant == "no_cvsi":
                pass
            elif variant == "swap":
                x_q, x_r = block_r(x_q, x_r), block_q(x_r, x_q)
            else:
                x_q, x_r = block_q(x_q, x_r), block_r(x_r, x_q)
        return x_q, x_r
    return interact


class StudyModel:
    """A CVSIRegistrar whose model records its forward (and CVSI block inputs) and runs one of
    INTERVENTIONS; ``token_stats`` (mean, std (C,)) drive ``norm_q``."""

    def __init__(self, weights: str, variant: str = "none", token_stats=None):
        self.registrar = CVSIRegistrar(weights)
        self.model = self.registrar.model
        self.variant = variant
        self.records: list[Recorded] = []
        self._block_inputs = {"q": [], "r": []}
        cvsi = self.model.cvsi
        if variant in ("no_q2r", "no_r2q", "no_cvsi", "swap"):
            cvsi.interact = interact_variant(cvsi, variant)
        for side, blocks in (("q", cvsi.blocks_q), ("r", cvsi.blocks_r)):
            for block in blocks:
                block.register_forward_hook(self._hook(block, side))
        original = self.model.forward_query

        def forward_query(batch, ref, **kw):
            self._block_inputs = {"q": [], "r": []}
            if variant == "norm_q" and token_stats is not None:
                batch = dict(batch, tokens_q=match_token_stats(batch["tokens_q"], batch["uv_c_q"],
                                                               self.model.config.crop_size, *token_stats))
            out = original(batch, ref, **kw)
            self.records.append(Recorded(batch, ref, out, self._block_inputs["q"], self._block_inputs["r"]))
            return out
        self.model.forward_query = forward_query

    def _hook(self, block, side):
        def hook(module, inputs, output):
            self._block_inputs[side].append((module, inputs[0].detach(), inputs[1].detach()))
        return hook


def match_token_stats(tokens, uv_c, crop_size, mean, std):
    """tokens (B, C, h, w) backbone tokens, uv_c (B, N, 2) crop pixels of the view's points ->
    tokens affinely mapped per channel so that the object tokens' mean and std are (mean, std) (C,)."""
    B, C, h, w = tokens.shape
    fg = sampled_token_mask(uv_c, (h, w), crop_size)            # (B, h w)
    flat = tokens.flatten(2)                                    # (B, C, h w)
    out = []
    for b in range(B):
        sel = flat[b][:, fg[b]]
        mu, sd = sel.mean(dim=1, keepdim=True), sel.std(dim=1, keepdim=True).clamp_min(1e-6)
        out.append((flat[b] - mu) / sd * std[:, None] + mean[:, None])
    return torch.stack(out).view(B, C, h, w)


def attention_weights(block, x, other) -> torch.Tensor:
    """CVSIBlock ``block``'s attention of x (B, M, d) over other (B, M', d) -> (B, heads, M, M')."""
    B, M, d = x.shape
    h = block.heads
    q = block.w_q(block.norm_in(x)).view(B, M, h, d // h).transpose(1, 2)
    k = block.w_k(block.norm_in(other)).view(B, -1, h, d // h).transpose(1, 2)
    return ((q @ k.transpose(-1, -2)) / math.sqrt(d // h)).softmax(dim=-1)


# ---------------------------------------------------------------------------- measures

def token_index(uv: np.ndarray, grid: int, crop_size: int) -> np.ndarray:
    """(N, 2) crop pixels -> (N,) row-major token indices of a grid x grid token map."""
    col = np.clip(np.floor(uv[:, 0] * grid / crop_size), 0, grid - 1).astype(int)
    row = np.clip(np.floor(uv[:, 1] * grid / crop_size), 0, grid - 1).astype(int)
    return row * grid + col


def correspondence_measures(model, rec: Recorded, T_gt: np.ndarray, diameter: float) -> dict:
    """Coarse correspondences and overlap of one recorded forward against the ground truth."""
    out, batch, ref = rec.out, rec.batch, rec.ref
    A = model._scores(out["coarse"][-1])[0].double().numpy()                # (Nq, Nr)
    pts_q = batch["pts_c_q"][0].double().numpy()
    pts_r = ref["pts_c"][0].double().numpy()
    moved = pts_q @ T_gt[:3, :3].T + T_gt[:3, 3]
    dist = np.linalg.norm(moved[:, None] - pts_r[None], axis=-1)
    right = dist < RIGHT_REL * diameter
    best = A.argmax(axis=1)
    overlap_gt_q = dist.min(axis=1) < RIGHT_REL * diameter
    o_q = torch.sigmoid(out["coarse"][-1]["overlap_logit_q"][0]).double().numpy()
    return {"mass_right": float((A * right).sum() / max(A.sum(), 1e-12)),
            "argmax_right": float(right[np.arange(len(best)), best].mean()),
            "overlap_true_q": float(o_q[overlap_gt_q].mean()) if overlap_gt_q.any() else float("nan"),
            "overlap_false_q": float(o_q[~overlap_gt_q].mean()) if (~overlap_gt_q).any() else float("nan"),
            "gt_overlap_share_q": float(overlap_gt_q.mean())}


def semantic_share(model, rec: Recorded) -> dict:
    """How much of the coarse decoder's input tokens (sem_proj(image features) + pos(geometry))
    is image: ||sem_proj(sem)|| / ||pos|| averaged over the query's (and the reference's) points."""
    from regtool.geometry.frames import global_reference_frame, to_frame
    from regtool.models.crops import sample_point_features

    cfg, batch, ref, out = model.config, rec.batch, rec.ref, rec.out
    B = out["cvsi_q"].shape[0]
    grid = int(round(math.sqrt(out["cvsi_q"].shape[1])))
    result = {}
    for side, x, uv, pts, radius in (("q", out["cvsi_q"], batch["uv_c_q"], batch["pts_c_q"], ref["radius"]),
                                     ("r", out["cvsi_r"], ref["uv_c"], ref["pts_c"], ref["radius"])):
        sem = sample_point_features(x.transpose(1, 2).reshape(B, -1, grid, grid), uv, cfg.crop_size)
        c, axes, _ = global_reference_frame(pts)
        pos = model.coarse.encode_geometry(to_frame(pts, c, axes, radius))["pos"]
        result[f"sem_to_pos_{side}"] = float((model.coarse.sem_proj(sem).norm(dim=-1) / pos.norm(dim=-1)).mean())
    return result


def attention_measures(model, rec: Recorded, query_view, ref_view, T_gt: np.ndarray) -> dict:
    """Per direction (q2r: query object tokens over reference tokens; r2q the reverse), averaged
    over blocks and heads: normalised entropy, mass on the other view's object tokens, and mass
    within one token (3 x 3 cells) of the ground-truth corresponding token."""
    cfg = model.config
    S = cfg.crop_size
    batch, ref = rec.batch, rec.ref
    grid = int(round(math.sqrt(rec.out["cvsi_q"].shape[1])))
    fg_q = sampled_token_mask(batch["uv_c_q"], (grid, grid), S)[0].numpy()
    fg_r = sampled_token_mask(ref["uv_c"], (grid, grid), S)[0].numpy()
    # ground-truth token of each coarse point in the other view (points projected through T_gt)
    crop_q, crop_r = cached_crop(query_view, S), cached_crop(ref_view, S)
    pts_q = batch["pts_c_q"][0].double().numpy()
    pts_r = ref["pts_c"][0].double().numpy()
    tok_q = token_index(batch["uv_c_q"][0].numpy(), grid, S)
    tok_r = token_index(ref["uv_c"][0].numpy(), grid, S)

    def project(points, K, crop):
        uv = points @ K.T
        return token_index(crop.to_crop(uv[:, :2] / uv[:, 2:3]), grid, S)
    gt_tok_in_r = project(pts_q @ T_gt[:3, :3].T + T_gt[:3, 3], ref_view.K, crop_r)
    T_inv = invert_transform(T_gt)
    gt_tok_in_q = project(pts_r @ T_inv[:3, :3].T + T_inv[:3, 3], query_view.K, crop_q)

    def near(target):        # (M,) bool tokens within one cell of the target token
        r0, c0 = divmod(int(target), grid)
        m = np.zeros(grid * grid, bool)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r, c = r0 + dr, c0 + dc
                if 0 <= r < grid and 0 <= c < grid:
                    m[r * grid + c] = True
        return m

    result = {}
    for name, blocks, fg_self, fg_other, src_tok, gt_tok in (
            ("q2r", rec.blocks_q, fg_q, fg_r, tok_q, gt_tok_in_r),
            ("r2q", rec.blocks_r, fg_r, fg_q, tok_r, gt_tok_in_q)):
        if not blocks:
            continue
        ent, mass_obj, mass_gt = [], [], []
        for block, x, other in blocks:
            attn = attention_weights(block, x, other)[0].double().numpy()   # (h, M, M')
            p = attn.mean(axis=0)                                            # heads averaged
            H = -(attn * np.log(attn + 1e-12)).sum(-1) / math.log(attn.shape[-1])
            ent.append(float(H[:, fg_self].mean()))
            mass_obj.append(float(p[fg_self][:, fg_other].sum(axis=1).mean()))
            mass_gt.append(float(np.mean([p[s, near(g)].sum() for s, g in zip(src_tok, gt_tok)])))
        result[name] = {"entropy": float(np.mean(ent)), "mass_on_object": float(np.mean(mass_obj)),
                        "mass_near_gt": float(np.mean(mass_gt)),
                        "uniform_near_gt": 9.0 / (grid * grid)}
    for side, key0, key1, fg in (("q", "cvsi_in_q", "cvsi_q", fg_q), ("r", "cvsi_in_r", "cvsi_r", fg_r)):
        x0, x1 = rec.out[key0][0].double().numpy()[fg], rec.out[key1][0].double().numpy()[fg]
        result[f"update_{side}"] = float(np.linalg.norm(x1 - x0) / max(np.linalg.norm(x0), 1e-12))
    return result


def pose_measures(T_est: np.ndarray, pair) -> dict:
    """Learned pose (T_ref_from_query) -> rotation error (deg), MSSD / d, (AR_MSSD + AR_MSPD) / 2."""
    T_query = invert_transform(T_est) @ pair.T_ref_m2c
    err = pose_errors(T_query, pair)
    width = pair.query.rgb.shape[1]
    ar = ar_mssd_mspd([err["mssd"]], [err["mspd"]], [pair.diameter], [width])
    return {"re_deg": err["re_deg"], "mssd_d": err["mssd"] / pair.diameter, "ar": ar,
            "right": bool(err["mssd"] < 0.1 * pair.diameter)}


def run_model(study: StudyModel, pairs, verifier: str | None, seed: int, detail: bool = True) -> list[dict]:
    """Every pair learned-only through ``study`` -> per pair its pose measures (+ correspondence,
    overlap and attention measures with ``detail``)."""
    reg = study.registrar
    rows = []
    for pair in pairs:
        ref_enc = reg.encode_reference(pair.ref, seed)
        query_view = reg._query_view(pair.query, ref_enc.view)
        study.records.clear()
        res = register_encoded(reg, [query_view], ref_enc, seed=seed,
                               verification=Verification(verifier=verifier))[0]
        T_gt = pair.T_ref_from_query
        row = {"pair": pair.pair_id, **pose_measures(res.transformation, pair)}
        rec = study.records[-1]
        candidates = [pose_measures(T.double().numpy(), pair) for T in rec.out["coarse_candidates"][0]]
        row["re_deg_learned0"] = candidates[0]["re_deg"]
        row["learned0_right"] = candidates[0]["right"]
        row["any_candidate_right"] = any(c["right"] for c in candidates)
        if detail:
            with torch.inference_mode():
                row.update(correspondence_measures(study.model, rec, T_gt, pair.diameter))
                row.update(attention_measures(study.model, rec, query_view, ref_enc.view, T_gt))
                row.update(semantic_share(study.model, rec))
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------- input statistics

def mask_rim(mask: np.ndarray, width: int = 2) -> np.ndarray:
    """(H, W) bool mask -> its inner rim of ``width`` pixels."""
    import cv2

    eroded = cv2.erode(mask.astype(np.uint8), np.ones((2 * width + 1, 2 * width + 1), np.uint8)) > 0
    return mask & ~eroded


def input_measures(obs) -> dict:
    """An Observation -> colour mean / std per RGB channel inside the mask (0-255), missing depth
    inside the mask and on its 2-px rim, and rim pixels whose depth jumps by more than 1 cm to a
    4-neighbour inside the mask (mask-to-depth misalignment, flying pixels)."""
    mask = np.asarray(obs.mask).astype(bool)
    rgb = np.asarray(obs.rgb, dtype=np.float64)[mask]
    depth = np.where(np.isfinite(obs.depth_m), obs.depth_m, 0.0)
    valid = depth > 0
    rim = mask_rim(mask)
    jump = np.zeros_like(mask)
    inside = mask & valid
    for axis in (0, 1):
        for shift in (1, -1):
            d_n, in_n = np.roll(depth, shift, axis), np.roll(inside, shift, axis)
            jump |= inside & in_n & (np.abs(depth - d_n) > 0.01)
    rim_valid = rim & valid
    return {"rgb_mean": rgb.mean(axis=0).tolist(), "rgb_std": rgb.std(axis=0).tolist(),
            "missing_inside": float(1 - valid[mask].mean()), "missing_rim": float(1 - valid[rim].mean()),
            "rim_jump_1cm": float(jump[rim_valid].mean()) if rim_valid.any() else 0.0,
            "mask_pixels": int(mask.sum())}


def view_tokens(registrar: CVSIRegistrar, view, seed: int = 0) -> dict:
    """A PreparedView -> its object tokens (M_fg, C) after the backbone, and (M_fg, d) after the
    model's token projection (and LayerNorm where the model has one)."""
    inputs, _ = registrar._inputs(view, seed)
    tokens = inputs["tokens"][None]                                       # (1, C, h, w)
    h, w = tokens.shape[-2:]
    fg = sampled_token_mask(inputs["uv_c"][None], (h, w), registrar.config.crop_size)[0]
    seq = tokens.flatten(2).transpose(1, 2)[0]
    with torch.inference_mode():
        proj = registrar.model.cvsi.project(seq[None])[0]
    return {"backbone": seq[fg].double().numpy(), "projected": proj[fg].double().numpy()}


def stats_distance(real: np.ndarray, train: np.ndarray) -> dict:
    """Object tokens of real queries (M, C) against training queries' (M', C) -> the mean over
    channels of |mean_real - mean_train| / std_train, of std_real / std_train, and the token norms."""
    mu_t, sd_t = train.mean(axis=0), train.std(axis=0) + 1e-9
    mu_r, sd_r = real.mean(axis=0), real.std(axis=0)
    return {"mean_shift_sd": float(np.mean(np.abs(mu_r - mu_t) / sd_t)), "std_ratio": float(np.mean(sd_r / sd_t)),
            "norm_real": float(np.linalg.norm(real, axis=1).mean()), "norm_train": float(np.linalg.norm(train, axis=1).mean())}


def training_queries(n: int, seed: int) -> list:
    """n rendered training-object pairs of the training protocol mix (regtool.data.pairs)."""
    from regtool.data.pairs import generate_pairs

    weights = np.array(list(TRAIN_MIX.values()))
    counts = np.maximum(1, np.round(n * weights / weights.sum()).astype(int))
    pairs = []
    for (protocol, _), k in zip(TRAIN_MIX.items(), counts):
        pairs += generate_pairs(protocol, int(k), seed=seed, split="train", n_objects=40)
    return pairs


# ---------------------------------------------------------------------------- report

def summarise(rows: list[dict], keys) -> dict:
    out = {}
    for k in keys:
        vals = [float(r[k]) for r in rows if k in r and r[k] is not None and np.isfinite(float(r[k]))]
        out[k] = float(np.median(vals)) if k in ("re_deg", "re_deg_learned0") else float(np.mean(vals)) if vals else float("nan")
    return out


def swapped_roles(pair):
    """The same pair with the roles swapped: the rendered view as the query, the real frame as the reference."""
    import dataclasses

    return dataclasses.replace(pair, pair_id=pair.pair_id + "_swapped", query=pair.ref, ref=pair.query,
                               T_query_m2c=pair.T_ref_m2c, T_ref_m2c=pair.T_query_m2c, query_visib_mask=None)


DETAIL = ("none", "no_q2r", "no_cvsi", "norm_q")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", default="data_samples/real/ycbv_000629,data_samples/real/ycbv_000001")
    ap.add_argument("--b0", default="b0", help="b0 weights (name or path)")
    ap.add_argument("--b0-verifier", default=None, help="b0's verifier (None: the shipped one)")
    ap.add_argument("--full", required=True, help="the full model's exported weights (regtool train --export-weights)")
    ap.add_argument("--full-verifier", required=True)
    ap.add_argument("--extra", action="append", default=[],
                    help="NAME=WEIGHTS: a further model run learned-only with b0's verifier (poses only)")
    ap.add_argument("--seeds", default="0,1,2", help="method seeds; the detail is recorded on the first")
    ap.add_argument("--protocol-seed", type=int, default=0)
    ap.add_argument("--train-queries", type=int, default=24, help="rendered training queries for the statistics")
    ap.add_argument("--interventions", default=",".join(INTERVENTIONS))
    ap.add_argument("--max-pairs", type=int, default=None, help="the first N pairs only (a quick look)")
    ap.add_argument("--out", default="reports/full_collapse")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from regtool.data.real_query import real_query_pairs

    pairs = [p for f in args.frames.split(",") for p in real_query_pairs(f, seed=args.protocol_seed)]
    pairs = pairs[:args.max_pairs] if args.max_pairs else pairs
    seeds = [int(x) for x in args.seeds.split(",")]
    train_pairs = training_queries(args.train_queries, seed=4100)
    report = {"pairs": [p.pair_id for p in pairs], "seeds": seeds, "models": {}}

    # input statistics: views' colour and depth, tokens of each model after the backbone and projection
    report["inputs"] = {"real_query": [input_measures(p.query) for p in pairs],
                        "real_pairs_ref": [input_measures(p.ref) for p in pairs],
                        "train_query": [input_measures(p.query) for p in train_pairs],
                        "train_ref": [input_measures(p.ref) for p in train_pairs]}
    tokens, train_backbone = {}, None
    for name, weights in (("full", args.full), ("b0", args.b0)):
        reg = CVSIRegistrar(weights)

        def collect(views):
            parts = [view_tokens(reg, reg._query_view(o, reg._ref_view(r))) for o, r in views]
            return {k: np.concatenate([p[k] for p in parts]) for k in ("backbone", "projected")}
        train_q = collect([(p.query, p.ref) for p in train_pairs])
        tokens[name] = {views: {k: stats_distance(got[k], train_q[k]) for k in got} for views, got in (
            ("real_query", collect([(p.query, p.ref) for p in pairs])),
            ("real_pairs_ref", collect([(p.ref, p.ref) for p in pairs])),
            ("train_ref", collect([(p.ref, p.ref) for p in train_pairs])))}
        train_backbone = train_q["backbone"] if train_backbone is None else train_backbone
    report["tokens"] = tokens
    token_stats = (torch.from_numpy(train_backbone.mean(axis=0)).float(),
                   torch.from_numpy(train_backbone.std(axis=0)).float())

    swapped = [swapped_roles(p) for p in pairs]
    conditions = [("b0", args.b0, args.b0_verifier, "none", pairs)]
    conditions += [(f"full:{v}", args.full, args.full_verifier, v, pairs) for v in args.interventions.split(",")]
    conditions += [("full, b0's verifier", args.full, args.b0_verifier, "none", pairs),
                   ("b0, full's verifier", args.b0, args.full_verifier, "none", pairs),
                   ("b0:norm_q", args.b0, args.b0_verifier, "norm_q", pairs),
                   ("b0, roles swapped", args.b0, args.b0_verifier, "none", swapped),
                   ("full, roles swapped", args.full, args.full_verifier, "none", swapped)]
    conditions += [(name, path, args.b0_verifier, "none", pairs) for name, path in (e.split("=", 1) for e in args.extra)]
    for name, weights, verifier, variant, these in conditions:
        runs = {}
        for k, seed in enumerate(seeds):
            study = StudyModel(weights, variant, token_stats)
            runs[seed] = run_model(study, these, verifier, seed,
                                   detail=k == 0 and variant in DETAIL and "swapped" not in name)
        report["models"][name] = runs
        print(name, [round(summarise(r, ("ar",))["ar"], 3) for r in runs.values()], flush=True)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "full_collapse.json").write_text(json.dumps(report, indent=1))
    (out / "full_collapse.md").write_text(render_markdown(report, args))
    print((out / "full_collapse.md").read_text())
    return 0


def render_markdown(report: dict, args) -> str:
    models, seeds = report["models"], report["seeds"]
    first = seeds[0]
    b0, full = models["b0"][first], models["full:none"][first]
    n = len(report["pairs"])
    lines = ["# Why the full model collapses on real queries", "",
             f"{n} real-query pairs of {args.frames} (protocol seed {args.protocol_seed}), method seeds "
             f"{','.join(map(str, seeds))}, learned-only (pool=None), b0 with its verifier, the full model with "
             "its own (extra rows: b0's). AR = (AR_MSSD + AR_MSPD) / 2; right: MSSD < 0.1 d; rotation errors: "
             "median over pairs; all: the mean over seeds (spread max - min of AR in brackets).", ""]
    lines += ["## Poses", "", "learned_0: the model's own best hypothesis (before the verifier picks); any candidate "
              "right: one of the 32 candidates the verifier picks among is right (the best a perfect pick could do).", "",
              "| model | AR (spread) | AR per seed | right | median rot. err (deg) | learned_0 right | learned_0 median rot. err | any candidate right |",
              "|---|---|---|---|---|---|---|---|"]
    keys = ("ar", "right", "re_deg", "re_deg_learned0", "learned0_right", "any_candidate_right")
    for name, runs in models.items():
        per = [summarise(r, keys) for r in runs.values()]
        ars = [p["ar"] for p in per]
        mean = {k: np.mean([p[k] for p in per]) for k in keys}
        lines.append(f"| {name} | {mean['ar']:.3f} ({max(ars) - min(ars):.3f}) | " + " / ".join(f"{a:.3f}" for a in ars)
                     + f" | {mean['right']:.2f} | {mean['re_deg']:.1f} | {mean['learned0_right']:.2f} | "
                     f"{mean['re_deg_learned0']:.1f} | {mean['any_candidate_right']:.2f} |")
    lines += ["", "Pairs wrong (MSSD >= 0.1 d) on at least two of the seeds (of three), and how many of the full "
              "model's such pairs each model gets wrong on at least two:", ""]
    def wrong_set(name):
        runs = list(models[name].values())
        return {i for i in range(n) if sum(not r[i]["right"] for r in runs) >= 2}
    sets = {name: wrong_set(name) for name in models if "swapped" not in name}
    ref_set = sets["full:none"]
    lines += ["| model | wrong pairs | of full's wrong pairs, wrong too |", "|---|---|---|"]
    for name, w in sets.items():
        lines.append(f"| {name} | {len(w)} | {len(w & ref_set)} of {len(ref_set)} |")
    wrong = [i for i, (a, b) in enumerate(zip(full, b0)) if b["right"] and not a["right"]]
    lines += ["", f"Seed {first}: full wrong and b0 right on {len(wrong)} of {n} pairs ("
              + ", ".join(report["pairs"][i].split("_", 3)[-1] for i in wrong) + "); full right and b0 wrong on "
              f"{sum(1 for a, b in zip(full, b0) if a['right'] and not b['right'])}.", ""]
    keys = ("mass_right", "argmax_right", "overlap_true_q", "overlap_false_q", "sem_to_pos_q", "sem_to_pos_r")
    lines += [f"## Coarse correspondences and overlap (means, seed {first})", "",
              "sem/pos: ||sem_proj(image features)|| / ||pos(geometry)|| of the coarse decoder's input tokens.", "",
              "| model | pairs | A mass on right pairs | best match right | overlap p, overlapping q pts | overlap p, others | sem/pos q | sem/pos r |",
              "|---|---|---|---|---|---|---|---|"]
    for name in models:
        if "mass_right" not in models[name][first][0]:
            continue
        for label, idx in (("all", range(n)), ("full wrong, b0 right", wrong)):
            s = summarise([models[name][first][i] for i in idx], keys)
            lines.append(f"| {name} | {label} | " + " | ".join(f"{s[k]:.3f}" for k in keys) + " |")
    lines += ["", f"## CVSI attention of the full model (means over object tokens, blocks, heads; seed {first})", "",
              "| direction | pairs | entropy | mass on object | mass within 1 token of GT | (uniform) | update norm |",
              "|---|---|---|---|---|---|---|"]
    for d, side in (("q2r", "q"), ("r2q", "r")):
        for label, idx in (("all", range(n)), ("full wrong, b0 right", wrong)):
            rows = [full[i] for i in idx if d in full[i]]
            if not rows:
                continue
            vals = [np.mean([r[d][k] for r in rows]) for k in ("entropy", "mass_on_object", "mass_near_gt")]
            lines.append(f"| {d} | {label} | " + " | ".join(f"{v:.3f}" for v in vals)
                         + f" | {rows[0][d]['uniform_near_gt']:.3f} | {np.mean([r[f'update_{side}'] for r in rows]):.3f} |")
    inp = report["inputs"]
    lines += ["", "## Inputs against training queries (means over views)", "",
              "| views | R mean | G mean | B mean | R std | G std | B std | missing depth inside | missing on rim | rim depth jump > 1 cm |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name, rows in inp.items():
        mu = np.mean([r["rgb_mean"] for r in rows], axis=0)
        sd = np.mean([r["rgb_std"] for r in rows], axis=0)
        lines.append(f"| {name} | " + " | ".join(f"{v:.0f}" for v in (*mu, *sd)) + " | "
                     + " | ".join(f"{np.mean([r[k] for r in rows]):.3f}" for k in ("missing_inside", "missing_rim", "rim_jump_1cm")) + " |")
    lines += ["", "## Object-token statistics against training queries' object tokens", "",
              "| model | views | stage | mean shift (train std) | std ratio | norm | train norm |", "|---|---|---|---|---|---|---|"]
    for model, per in report["tokens"].items():
        for views, stages in per.items():
            for stage, s in stages.items():
                lines.append(f"| {model} | {views} | {stage} | {s['mean_shift_sd']:.2f} | {s['std_ratio']:.2f} | "
                             f"{s['norm_real']:.2f} | {s['norm_train']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
