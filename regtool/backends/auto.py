"""Backend "auto": a deprecated alias of the default ``cvsi`` under its first option names.

``auto`` became the default ``cvsi`` (the same early stop and pool); its options map to cvsi's
and ``register``'s: ``fallback_below`` -> ``stop_above``, ``fallback`` -> ``pool``,
``calibration`` -> ``register(..., verifier=...)``. Using it warns (DeprecationWarning); the
result carries the old info keys p_cvsi, fallback_run and chosen.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

from regtool.backends.cvsi import DEFAULT_POOL, POOL_BACKENDS, STOP_ABOVE
from regtool.backends.registry import Backend, get_backend, register_backend
from regtool.errors import InputError


@register_backend("auto")
class AutoBackend(Backend):
    """Deprecated: ``cvsi`` with ``stop_above=fallback_below``, ``pool=fallback``."""

    needs_image = True

    @dataclass
    class Options:
        """Options of the deprecated ``auto``: the default ``cvsi``'s options under older names.

        Attributes:
            weights: cvsi checkpoint (name or path); None: the default.
            calibration: verifier JSON (scorers and calibration); None: the weights' own.
            fallback_below: cvsi's stop_above.
            fallback: cvsi's pool (at least one member).
            device: "cpu" or "cuda".
        """

        weights: str | None = None
        calibration: str | None = None
        fallback_below: float = STOP_ABOVE
        fallback: str | list = DEFAULT_POOL
        device: str = "cpu"

        def __post_init__(self):
            if not 0 <= self.fallback_below <= 1:
                raise InputError(f"fallback_below: expected a probability in [0, 1], got {self.fallback_below}")
            names = [self.fallback] if isinstance(self.fallback, str) else self.fallback
            if not isinstance(names, (list, tuple)) or not names or any(n not in POOL_BACKENDS for n in names) \
                    or len(set(names)) != len(names):
                raise InputError(f"fallback: expected one of {POOL_BACKENDS} or a list of distinct ones, "
                                 f"got {self.fallback!r}")
            self.fallback = tuple(names)

    def __init__(self, options):
        from regtool.verify import Verifier

        super().__init__(options)
        warnings.warn("method 'auto' is the default 'cvsi' under older option names and will be removed: use "
                      "method='cvsi' (fallback_below -> stop_above, fallback -> pool, calibration -> verifier=)",
                      DeprecationWarning, stacklevel=2)
        if Verifier.load(options.calibration).calibration is None:
            raise InputError(f"calibration: {options.calibration or 'the shipped verifier'} has no calibration "
                             "(fit one with examples/calibrate_auto.py)")
        self.cvsi = get_backend("cvsi", {"weights": options.weights, "device": options.device,
                                         "pool": list(options.fallback), "stop_above": options.fallback_below})

    def propose(self, query, ref, seed: int):
        return self.cvsi.propose(query, ref, seed)

    def propose_reverse(self, query, ref, seed: int, first_index: int = 0):
        return self.cvsi.propose_reverse(query, ref, seed, first_index)

    def estimate(self, query, ref, seed: int):
        return self.cvsi.estimate(query, ref, seed)
