"""What CVSI does to the image tokens of a pair: attention maps and tokens before/after.

``cvsi_token_maps(model, query_view, ref_view)`` runs the frozen backbone and the CVSI blocks of a
CVSIRegistrationModel on the two masked crops and returns, on the (h, w) token grid:
tokens before CVSI (projected), after CVSI, and the last block's attention of every query token
over the reference tokens (mean over heads), recomputed from that block's own projections.
"""
from __future__ import annotations

import numpy as np
import torch


def block_attention(block, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """A CVSIBlock's attention weights: x (B, M, d) attending to other (B, M', d) ->
    (B, heads, M, M') softmax(Q K^T / sqrt(d_head)), the weights its forward pass uses."""
    B, M, d = x.shape
    h = block.heads
    q = block.w_q(block.norm_in(x)).view(B, M, h, d // h).transpose(1, 2)
    k = block.w_k(block.norm_in(other)).view(B, -1, h, d // h).transpose(1, 2)
    return torch.softmax(q @ k.transpose(-1, -2) / (d // h) ** 0.5, dim=-1)


@torch.inference_mode()
def cvsi_token_maps(model, query_view, ref_view, seed: int = 0) -> dict:
    """PreparedViews of query and reference -> dict of numpy arrays:
    crop_q, crop_r (S, S, 3) uint8; grid (h, w); before_q, before_r (M, d) projected tokens;
    after_q, after_r (M, d) tokens after CVSI; attention_q_to_r (M, M) last block, head mean
    (all zeros when CVSI is off)."""
    from regtool.models.inputs import view_inputs

    model.eval()
    crops, tokens = {}, {}
    for side, view in (("q", query_view), ("r", ref_view)):
        crop = view_inputs(view, model.config, seed)["crop"][None]
        grid_tokens = model.image_tokens(crop)
        crops[side] = (crop[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        tokens[side] = model.cvsi.project(grid_tokens.flatten(2).transpose(1, 2))
        grid = tuple(grid_tokens.shape[-2:])
    x_q, x_r = tokens["q"], tokens["r"]
    attention = torch.zeros(x_q.shape[1], x_r.shape[1])
    for block_q, block_r in zip(model.cvsi.blocks_q, model.cvsi.blocks_r):
        attention = block_attention(block_q, x_q, x_r)[0].mean(0)
        x_q, x_r = block_q(x_q, x_r), block_r(x_r, x_q)
    return {"crop_q": crops["q"], "crop_r": crops["r"], "grid": grid,
            "before_q": tokens["q"][0].numpy(), "before_r": tokens["r"][0].numpy(),
            "after_q": x_q[0].numpy(), "after_r": x_r[0].numpy(),
            "attention_q_to_r": attention.numpy()}
