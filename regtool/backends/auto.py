"""Backend "auto": the learned pose when the verifier finds it probably right, else also the
training-free fallback backends.

Algorithm: ``cvsi`` with its early stop (``stop_above``): the model's candidates are selected by
the render-and-compare verifier (``regtool.verify``), the best of them refined first; when the
calibrated probability that the selected learned pose is right (MSSD < 0.1 x diameter, given its
rivals: its ``res.confidence``) is below ``fallback_below``, the ``fallback`` backends (default
``vfm_fpfh`` and ``ppf``, cvsi's pool) run too and the verifier's selection score picks among the
learned candidates and their poses. With its defaults it is the default ``cvsi`` (the same
threshold, cvsi.STOP_ABOVE, and the same pool), kept as a method name of its own with its own
option names. The verifier and its calibration ship as ``regtool/weights/verifier.json``
(examples/calibrate_auto.py, examples/recalibrate_consensus.py).
"""
from __future__ import annotations

from dataclasses import dataclass

from regtool.backends.cvsi import STOP_ABOVE
from regtool.backends.registry import Backend, BackendOutput, get_backend, register_backend
from regtool.errors import InputError

FALLBACK_BACKENDS = ("vfm_fpfh", "fpfh_ransac", "fpfh_fgr", "ppf")


@register_backend("auto")
class AutoBackend(Backend):
    """cvsi whose pool runs only below a verified probability (see the module docstring)."""

    needs_image = True

    @dataclass
    class Options:
        weights: str | None = None          # cvsi checkpoint; None: the shipped one
        calibration: str | None = None      # verifier JSON (scorers + calibration); None: the shipped one
        fallback_below: float = STOP_ABOVE  # calibrated probability under which the fallback runs too
        fallback: str | list = ("vfm_fpfh", "ppf")   # training-free backend(s) run below it
        device: str = "cpu"

        def __post_init__(self):
            if not 0 <= self.fallback_below <= 1:
                raise InputError(f"fallback_below: expected a probability in [0, 1], got {self.fallback_below}")
            names = [self.fallback] if isinstance(self.fallback, str) else self.fallback
            if not isinstance(names, (list, tuple)) or not names or any(n not in FALLBACK_BACKENDS for n in names) \
                    or len(set(names)) != len(names):
                raise InputError(f"fallback: expected one of {FALLBACK_BACKENDS} or a list of distinct ones, "
                                 f"got {self.fallback!r}")
            self.fallback = tuple(names)

    def __init__(self, options):
        from regtool.verify import Verifier

        super().__init__(options)
        if Verifier.load(options.calibration).calibration is None:
            raise InputError(f"calibration: {options.calibration or 'the shipped verifier'} has no calibration "
                             "(fit one with examples/calibrate_auto.py)")
        self.cvsi = get_backend("cvsi", {"weights": options.weights, "device": options.device,
                                         "pool": list(options.fallback), "stop_above": options.fallback_below,
                                         "verifier": options.calibration})

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        out = self.cvsi.estimate(query, ref, seed)
        selected = out.info.get("selected", "learned_0")
        out.info.update(p_cvsi=out.info.get("p_learned"), fallback_run=bool(out.info.get("pool_run", False)),
                        chosen="cvsi" if selected.startswith("learned_") else selected)
        return out
