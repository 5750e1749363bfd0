"""Backend "auto": the learned model with a calibrated confidence, and a training-free fallback.

Algorithm: run ``cvsi`` (learned hypotheses only, verified); map its raw score through the
isotonic calibration fitted on validation pairs (probability that MSSD < 0.1 x diameter); when
that probability is below ``fallback_below``, run ``vfm_fpfh`` too and keep whichever of the two
has the higher calibrated probability. ``res.confidence`` is that calibrated probability.
Each method's raw score is the one its calibration names (``"feature"``): the backend's own
confidence, or the fitness of its pose at 2% of the reference extent (``regtool.api.FitScorer``).
The calibration ships as ``regtool/weights/auto_calibration.json`` (examples/calibrate_auto.py).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from regtool.backends.registry import Backend, BackendFailure, BackendOutput, get_backend, register_backend
from regtool.errors import InputError

DEFAULT_CALIBRATION = Path(__file__).resolve().parents[1] / "weights" / "auto_calibration.json"


def load_calibrations(path) -> dict:
    """JSON {"cvsi": {x, y[, feature]}, "vfm_fpfh": {...}, ...} -> {name: (feature, IsotonicCalibration)}."""
    from regtool.eval.calibration import CALIBRATION_FEATURES, IsotonicCalibration

    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration: {path} does not exist (fit one with examples/calibrate_auto.py)")
    data = json.loads(path.read_text())
    missing = {"cvsi", "vfm_fpfh"} - set(data)
    if missing:
        raise InputError(f"calibration: {path} lacks {sorted(missing)}")
    out = {}
    for name in ("cvsi", "vfm_fpfh"):
        feature = data[name].get("feature", "confidence")
        if feature not in CALIBRATION_FEATURES:
            raise InputError(f"calibration: {path} {name}.feature: expected one of {CALIBRATION_FEATURES}, "
                             f"got {feature!r}")
        out[name] = (feature, IsotonicCalibration.from_dict(data[name]))
    return out


@register_backend("auto")
class AutoBackend(Backend):
    """cvsi, calibrated, with vfm_fpfh as the fallback (see the module docstring)."""

    needs_image = True

    @dataclass
    class Options:
        weights: str | None = None          # cvsi checkpoint; None: the shipped one
        calibration: str | None = None      # calibration JSON; None: the shipped one
        fallback_below: float = 0.5         # calibrated probability under which vfm_fpfh runs too
        device: str = "cpu"

        def __post_init__(self):
            if not 0 <= self.fallback_below <= 1:
                raise InputError(f"fallback_below: expected a probability in [0, 1], got {self.fallback_below}")

    def __init__(self, options):
        super().__init__(options)
        self.calibrations = load_calibrations(options.calibration or DEFAULT_CALIBRATION)
        self.learned = get_backend("cvsi", {"weights": options.weights, "device": options.device, "pool": None})
        self.fallback = get_backend("vfm_fpfh", {"device": options.device})

    def _probability(self, name: str, out: BackendOutput, query, ref) -> float:
        from regtool.api import FITNESS_THRESHOLD_REL, FitScorer

        feature, calibration = self.calibrations[name]
        if feature == "fitness":
            raw = FitScorer(query, ref, FITNESS_THRESHOLD_REL * ref.extent)(out.transformation)[0]
        else:
            raw = out.confidence
        return float(calibration(raw))

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        out = self.learned.estimate(query, ref, seed)
        p_learned = self._probability("cvsi", out, query, ref)
        info = {**out.info, "p_cvsi": p_learned, "chosen": "cvsi"}
        best, p_best = out, p_learned
        if p_learned < self.options.fallback_below:
            try:
                alt = self.fallback.estimate(query, ref, seed)
                p_alt = self._probability("vfm_fpfh", alt, query, ref)
                info["p_vfm_fpfh"] = p_alt
                if p_alt > p_learned:
                    best, p_best = alt, p_alt
                    info.update({f"vfm_{k}": v for k, v in alt.info.items() if k != "failure"}, chosen="vfm_fpfh")
            except BackendFailure as exc:
                info["fallback_failure"] = str(exc)
        timings = dict(out.timings)
        if best is not out:
            timings.update({f"fallback_{k}": v for k, v in best.timings.items()})
        return BackendOutput(best.transformation, best.query_points, best.ref_points, best.correspondences,
                             p_best, timings=timings, info=info)
