"""Evaluation: pose errors (VSD, MSSD, MSPD, ADD, ADD-S), recalls, AUC, and the benchmark runner.

Metrics take (4, 4) object-to-camera poses in metres; see ``regtool.eval.metrics``. The benchmark
(``regtool bench``) lives in ``regtool.eval.bench`` and its tables and plots in
``regtool.eval.report``.
"""
from regtool.eval.metrics import (
    VSD_DELTA_M,
    VSD_TAUS,
    add,
    add_or_adds,
    adds,
    as_symmetries,
    depth_to_distance,
    is_symmetric,
    load_models_info,
    mspd,
    mssd,
    rotation_error,
    symmetries_from_models_info,
    translation_error,
    visibility_mask,
    vsd,
    vsd_from_depths,
)
from regtool.eval.recalls import (
    BOP_CORRECT_THRESHOLDS,
    MSPD_THRESHOLDS_PX,
    add_recall,
    ar_bop,
    ar_mspd,
    ar_mssd,
    ar_vsd,
    auc,
    auroc,
    recall,
    reliability,
)

__all__ = [
    "VSD_DELTA_M", "VSD_TAUS", "BOP_CORRECT_THRESHOLDS", "MSPD_THRESHOLDS_PX",
    "add", "add_or_adds", "adds", "as_symmetries", "depth_to_distance", "is_symmetric",
    "load_models_info", "mspd", "mssd", "rotation_error", "symmetries_from_models_info",
    "translation_error", "visibility_mask", "vsd", "vsd_from_depths",
    "add_recall", "ar_bop", "ar_mspd", "ar_mssd", "ar_vsd", "auc", "auroc", "recall", "reliability",
]
