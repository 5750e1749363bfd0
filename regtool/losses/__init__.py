"""Training losses: InfoNCE matching + WBCE overlap, RAGC, IVSP, and the target builder."""
from regtool.losses.ivsp import ivsp_affinity_loss, ivsp_loss, ivsp_view_loss
from regtool.losses.matching import infonce_matching_loss, overlap_wbce_loss
from regtool.losses.ragc import rac_normalisation, ragc_loss, ragc_targets
from regtool.losses.targets import (
    compute_losses,
    fine_init_from_gt,
    match_targets,
    pad_symmetries,
    symmetric_relative_poses,
    training_sample,
    visible_at_pixels,
)

__all__ = ["compute_losses", "fine_init_from_gt", "infonce_matching_loss", "ivsp_affinity_loss", "ivsp_loss", "ivsp_view_loss",
           "match_targets", "overlap_wbce_loss", "pad_symmetries", "training_sample", "rac_normalisation", "ragc_loss", "ragc_targets",
           "symmetric_relative_poses", "visible_at_pixels"]
