"""Backend "auto": the learned model, a verified confidence, and a training-free fallback.

Algorithm: run ``cvsi`` (learned hypotheses only, selected by the verifier); score its pose with
the render-and-compare verifier (``regtool.verify``) and map that score through the verifier's
calibration (probability that MSSD < 0.1 x diameter, fitted on tuning pairs of validation
objects); when that probability is below ``fallback_below``, run ``vfm_fpfh`` too, verify its
pose the same way and keep whichever of the two is more probably right. ``res.confidence`` is
that calibrated probability. The verifier and its calibration ship as
``regtool/weights/verifier.json`` (examples/calibrate_auto.py).
"""
from __future__ import annotations

from dataclasses import dataclass

from regtool.backends.registry import Backend, BackendFailure, BackendOutput, get_backend, register_backend
from regtool.errors import InputError


@register_backend("auto")
class AutoBackend(Backend):
    """cvsi, verified, with vfm_fpfh as the fallback (see the module docstring)."""

    needs_image = True

    @dataclass
    class Options:
        weights: str | None = None          # cvsi checkpoint; None: the shipped one
        calibration: str | None = None      # verifier JSON (scorer + calibration); None: the shipped one
        fallback_below: float = 0.5         # calibrated probability under which vfm_fpfh runs too
        device: str = "cpu"

        def __post_init__(self):
            if not 0 <= self.fallback_below <= 1:
                raise InputError(f"fallback_below: expected a probability in [0, 1], got {self.fallback_below}")

    def __init__(self, options):
        from regtool.verify import Verifier

        super().__init__(options)
        self.verifier = Verifier.load(options.calibration)
        if self.verifier.calibration is None:
            raise InputError(f"calibration: {options.calibration or 'the shipped verifier'} has no calibration "
                             "(fit one with examples/calibrate_auto.py)")
        self.learned = get_backend("cvsi", {"weights": options.weights, "device": options.device, "pool": None,
                                            "verifier": options.calibration})
        self.fallback = get_backend("vfm_fpfh", {"device": options.device})

    def _probability(self, out: BackendOutput, query, ref) -> float:
        from regtool.verify import verify_pose

        return verify_pose(query, ref, out.transformation, self.verifier)[0]

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        out = self.learned.estimate(query, ref, seed)
        p_learned = self._probability(out, query, ref)
        info = {**out.info, "p_cvsi": p_learned, "chosen": "cvsi"}
        best, p_best = out, p_learned
        if p_learned < self.options.fallback_below:
            try:
                alt = self.fallback.estimate(query, ref, seed)
                p_alt = self._probability(alt, query, ref)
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
