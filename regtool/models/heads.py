"""Per-point heads on decoded features: matching projection, overlap score, RAC coordinates."""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


def mlp(dims: list[int]) -> nn.Sequential:
    layers = []
    for a, b in zip(dims[:-2], dims[1:-1]):
        layers += [nn.Linear(a, b), nn.GELU()]
    layers.append(nn.Linear(dims[-2], dims[-1]))
    return nn.Sequential(*layers)


class StageHeads(nn.Module):
    """Heads of one stage (coarse or fine), shared by all its decoder blocks.

    features (B, N + 1, C) (last row = background token) ->
      match (B, N + 1, C) L2-normalised matching features,
      overlap_logit (B, N) (sigmoid = probability that the point has a counterpart),
      rac (B, N, 3) predicted reference-anchored coordinates (RAGC head; None when disabled).
    The correlation logits are ``match_q @ match_r^T / temperature`` (temperature learnable).
    """

    def __init__(self, dim: int, temperature: float, use_ragc: bool):
        super().__init__()
        self.match = nn.Linear(dim, dim)
        self.overlap = mlp([dim, dim // 2, 1])
        self.rac = mlp([dim, dim, dim // 2, 3]) if use_ragc else None
        self.log_inv_temperature = nn.Parameter(torch.tensor(math.log(1.0 / temperature)))

    def forward(self, features: torch.Tensor) -> dict:
        pts = features[:, :-1]
        return {"match": F.normalize(self.match(features), dim=-1),
                "overlap_logit": self.overlap(pts)[..., 0],
                "rac": None if self.rac is None else self.rac(pts)}

    def correlation_logits(self, match_q: torch.Tensor, match_r: torch.Tensor) -> torch.Tensor:
        """(B, Nq + 1, C), (B, Nr + 1, C) -> (B, Nq + 1, Nr + 1) temperature-scaled similarities
        (last row / column: background). The background-background entry is unused."""
        scale = self.log_inv_temperature.clamp(max=math.log(100.0)).exp()
        return scale * match_q @ match_r.transpose(1, 2)
