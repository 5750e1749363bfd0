"""ModelConfig: every size, threshold and ablation switch of the CVSI registration model.

One dataclass, saved inside every checkpoint (``to_dict`` / ``from_dict``), so a checkpoint
rebuilds its own model. Named presets: ``ModelConfig.preset("default" | "tiny" | "paper")``.
Units: distances written ``*_grf`` are in GRF-normalised units (the reference cloud's max radius
around its centroid is 1); ``*_rel`` values are fractions of the reference radius.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from regtool.errors import InputError


@dataclass
class ModelConfig:
    # image backbone (frozen) and crops
    backbone: str = "efficientnet_lite0"
    backbone_weights: str | None = None     # local checkpoint path for ViT backbones
    backbone_dim: int | None = None         # filled in when the model is built (token channels)
    crop_size: int = 224

    # CVSI (cross-view semantic interaction) over image tokens
    use_cvsi: bool = True
    cvsi_shared: bool = True                # one cross-attention module for both directions
    cvsi_blocks: int = 3                    # L (0 disables the blocks but keeps the projection)
    cvsi_heads: int = 8
    cvsi_dim: int = 128                     # low-dimensional token space
    cvsi_ffn_mult: int = 2
    cvsi_gate_init: float | None = 0.0      # LayerScale gates' initial value (None: no gates)
    cvsi_input_norm: bool = True            # LayerNorm after the token projection (B0 too)

    # points
    n_coarse: int = 128                     # N_c
    n_fine: int = 512                       # N_f
    use_fine: bool = True

    # geometric encoder / decoder
    dim: int = 128
    heads: int = 4
    decoder_depth: int = 3                  # coarse GeoTransformer blocks (self + cross)
    fine_decoder_depth: int = 2
    ffn_mult: int = 2
    coarse_knn: int = 0                     # self-attention neighbourhood (0: all points)
    fine_knn: int = 24
    angle_k: int = 3                        # neighbours for the triplet-angle embedding
    geo_dim: int = 32                       # geometric structure embedding channels
    sigma_d_grf: float = 0.2                # distance sinusoid scale, GRF units
    sigma_a_deg: float = 15.0
    lrf_k: int = 16                         # neighbourhood of the fine-stage local reference frames

    # matching
    temperature: float = 0.1                # initial softmax temperature of the correlation
    use_overlap_in_correlation: bool = True

    # coarse pose hypotheses
    n_triplets: int = 2000                  # sampled correspondence triplets (paper: 6000)
    n_hypotheses: int = 300                 # kept by residual ranking, then scored
    inlier_rel: float = 0.1                 # inlier distance, fraction of the reference radius
    fine_inlier_rel: float = 0.05           # fine inlier distance: max(this x radius,
    fine_inlier_spacing: float = 2.0        #   this x mean spacing of the fine reference points)
    fine_svd_iters: int = 2                 # reweighted SVD rounds in the fine stage

    # losses (training only)
    use_ragc: bool = True
    use_ivsp: bool = True
    lambda_ragc: float = 1.0
    lambda_ivsp: float = 1.0
    ragc_beta: float = 0.05                 # SmoothL1 beta in RAC units (coordinates |u| <= 0.91)
    ragc_frame: str = "grf"                 # RAC axes: "grf" (the reference's GRF, which the
                                            #   decoder can see) or "camera" (first release)
    ivsp_form: str = "mse"                  # "mse": squared error of clipped affinities (minimal
                                            #   at the teacher); "paper": -centred teacher x student
    ivsp_foreground_only: bool = True       # only tokens that the view's points sample
    ivsp_detach_input: bool = True          # IVSP trains the CVSI blocks only, not the projection
    match_radius_factor: float = 1.25       # positive radius = this x mean spacing of the stage
    overlap_pos_weight: float | None = None  # None: balance positives/negatives per batch
    fine_init_rot_deg: float = 15.0         # training: GT perturbed by this rotation (max, deg)
    fine_init_trans_rel: float = 0.1        # ... and this translation (fraction of the diameter)

    def __post_init__(self):
        for name in ("cvsi_dim", "dim", "n_coarse", "n_fine", "heads", "cvsi_heads", "n_triplets",
                     "n_hypotheses", "crop_size", "geo_dim"):
            if int(getattr(self, name)) <= 0:
                raise InputError(f"ModelConfig.{name}: expected a positive integer, got {getattr(self, name)}")
        if self.dim % self.heads or self.cvsi_dim % self.cvsi_heads:
            raise InputError("ModelConfig: dim must be divisible by heads and cvsi_dim by cvsi_heads")
        if self.cvsi_blocks < 0 or self.decoder_depth < 1 or self.fine_decoder_depth < 1:
            raise InputError("ModelConfig: cvsi_blocks >= 0, decoder depths >= 1 expected")
        if self.ragc_frame not in ("grf", "camera"):
            raise InputError(f"ModelConfig.ragc_frame: expected 'grf' or 'camera', got {self.ragc_frame!r}")
        if self.ivsp_form not in ("mse", "paper"):
            raise InputError(f"ModelConfig.ivsp_form: expected 'mse' or 'paper', got {self.ivsp_form!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        """Fields missing from ``values`` take their default, except the fields added after the
        first release (``LEGACY_VALUES``): a config written before them rebuilds the old model."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(f"ModelConfig: unknown field(s) {unknown}")
        return cls(**{**LEGACY_VALUES, **values})

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        """Named configurations: "default" (CPU-trainable), "tiny" (tests), "paper" (Table VIII size)."""
        if name not in PRESETS:
            raise InputError(f"ModelConfig preset: unknown {name!r}; available: {sorted(PRESETS)}")
        return cls(**PRESETS[name])


# What the first release's models were, for configs (checkpoints, YAML files) written before
# these fields existed.
LEGACY_VALUES: dict[str, object] = dict(cvsi_gate_init=None, cvsi_input_norm=False, ragc_frame="camera",
                                        ivsp_form="paper", ivsp_foreground_only=False, ivsp_detach_input=False)

PRESETS: dict[str, dict] = {
    "default": {},
    "tiny": dict(geo_dim=16, cvsi_blocks=1, cvsi_heads=2, cvsi_dim=32, dim=32, heads=2, decoder_depth=2,
                 fine_decoder_depth=1, n_coarse=48, n_fine=96, fine_knn=12, lrf_k=8, n_triplets=400,
                 n_hypotheses=64),
    "paper": dict(n_coarse=196, n_fine=2048, dim=256, geo_dim=256, heads=8, cvsi_dim=256, decoder_depth=3,
                  fine_decoder_depth=3, fine_knn=32, n_triplets=6000, n_hypotheses=300),
}
