"""Backend "auto": the learned model, a verified confidence, and a training-free fallback.

Algorithm: run ``cvsi`` (learned hypotheses only, selected by the verifier); score its pose with
the render-and-compare verifier (``regtool.verify``) and map that score through the verifier's
calibration (probability that MSSD < 0.1 x diameter, fitted on tuning pairs of validation
objects); when that probability is below ``fallback_below``, run the ``fallback`` backends
(default ``vfm_fpfh`` and ``ppf``, cvsi's default pool) too and keep the pose the verifier's
selection score ranks first among the learned one and theirs: the default ``cvsi``'s choice, paid
for only when the learned pose looks wrong. The verifier and its calibration ship as
``regtool/weights/verifier.json`` (examples/calibrate_auto.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regtool.backends.registry import Backend, BackendFailure, BackendOutput, get_backend, register_backend
from regtool.errors import InputError

FALLBACK_BACKENDS = ("vfm_fpfh", "fpfh_ransac", "fpfh_fgr", "ppf")


@register_backend("auto")
class AutoBackend(Backend):
    """cvsi, verified, with vfm_fpfh as the fallback (see the module docstring)."""

    needs_image = True

    @dataclass
    class Options:
        weights: str | None = None          # cvsi checkpoint; None: the shipped one
        calibration: str | None = None      # verifier JSON (scorer + calibration); None: the shipped one
        fallback_below: float = 0.5         # calibrated probability under which the fallback runs too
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
        self.verifier = Verifier.load(options.calibration)
        if self.verifier.calibration is None:
            raise InputError(f"calibration: {options.calibration or 'the shipped verifier'} has no calibration "
                             "(fit one with examples/calibrate_auto.py)")
        self.learned = get_backend("cvsi", {"weights": options.weights, "device": options.device, "pool": None,
                                            "verifier": options.calibration})
        self.fallbacks = {name: get_backend(name, {"device": options.device} if name == "vfm_fpfh" else {})
                          for name in options.fallback}

    def estimate(self, query, ref, seed: int) -> BackendOutput:
        from time import perf_counter

        from regtool.verify import PoseVerifier

        out = self.learned.estimate(query, ref, seed)
        verifier = PoseVerifier(query, ref)
        terms = verifier.terms(out.transformation[None])
        p_learned = float(self.verifier.probability_of(terms)[0])
        info = {**out.info, "p_cvsi": p_learned, "chosen": "cvsi"}
        best, p_best, timings = out, p_learned, dict(out.timings)
        if p_learned < self.options.fallback_below:
            outputs = {"cvsi": out}
            for name, backend in self.fallbacks.items():
                t0 = perf_counter()
                try:
                    outputs[name] = backend.estimate(query, ref, seed)
                except BackendFailure as exc:
                    info[f"fallback_failure_{name}"] = str(exc)
                timings[f"fallback_{name}"] = perf_counter() - t0
            names = list(outputs)
            terms = verifier.terms(np.stack([o.transformation for o in outputs.values()]))
            scores, probs = self.verifier.scorer(terms), self.verifier.probability_of(terms)
            info.update({f"p_{n}": float(p) for n, p in zip(names, probs)},
                        fallback_scores={n: float(s) for n, s in zip(names, scores)})
            pick = int(np.argmax(scores))
            if pick > 0:
                best, p_best = outputs[names[pick]], float(probs[pick])
                info.update({f"{names[pick]}_{k}": v for k, v in best.info.items() if k != "failure"},
                            chosen=names[pick])
        return BackendOutput(best.transformation, best.query_points, best.ref_points, best.correspondences,
                             p_best, timings=timings, info=info)
