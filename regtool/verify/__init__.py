"""Pose verification: does a candidate pose explain what both cameras saw? (no ground truth)

    from regtool.verify import score_poses
    scores, terms = score_poses(query_view, ref_view, poses)   # poses (K, 4, 4) T_ref_from_query

- ``render_compare``: the render-and-compare terms (depth consistency both ways, free-space
  violations, silhouette, colour; and, for a verifier that reads them, surface-normal agreement,
  depth residual, the share of the mask explained and the visible overlap the pose implies) of
  many poses at once (``PoseVerifier``);
- ``scoring``: the hand-set and the learned combination, the calibrated confidence
  (``Verifier``, ``score_poses``, ``verify_pose``) and the keep-if-better rule of refinements
  (``keep_if_better``, ``refine_checked``);
- ``fit``: fitness / coverage / inlier RMSE by 3-D nearest neighbours (``FitScorer``, ``evaluate_fit``);
- ``calibration``: the isotonic map of a score to P(MSSD < 0.1 d) (``IsotonicCalibration``).

Backends and the public API import from here; nothing here imports ``regtool.api`` or
``regtool.eval``, nor torch.
"""
from regtool.verify.calibration import CALIBRATION_FEATURES, IsotonicCalibration, fit_isotonic
from regtool.verify.fit import FITNESS_THRESHOLD_REL, FITNESS_VOXEL_REL, FitScorer, evaluate_fit
from regtool.verify.render_compare import TERM_NAMES, PoseVerifier
from regtool.verify.scoring import (HandScorer, LinearScorer, Verifier, keep_if_better, refine_checked, score_poses,
                                   verify_pose)

__all__ = ["CALIBRATION_FEATURES", "FITNESS_THRESHOLD_REL", "FITNESS_VOXEL_REL", "FitScorer", "HandScorer",
           "IsotonicCalibration", "LinearScorer", "PoseVerifier", "TERM_NAMES", "Verifier", "evaluate_fit",
           "fit_isotonic", "keep_if_better", "refine_checked", "score_poses", "verify_pose"]
