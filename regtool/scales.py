"""Metric or relative scales of the backends' options: one resolution rule for every backend.

Every length option of a backend exists twice: ``<name>_rel``, a fraction of the REFERENCE
extent (the default: object-sized inputs of any size work unchanged), and ``<name>``, the same
length in metres (default None). A metric value, when given, wins:

    length (m) = <name>            if <name> is not None     (source "metric")
               = <name>_rel x extent                          (source "relative")

Scene-sized point clouds (a room, a 3DMatch fragment) want metric values: 4% of a 3 m room is a
12 cm voxel, far coarser than the 2-3 cm Open3D users pick. ``res.info["scale"]`` records which
rule each backend used:

    {"extent": 3.1, "source": "metric", "voxel": 0.025, "sources": {"voxel": "metric"}}

``source`` is the source of the first (main) length, normally the voxel.
"""
from __future__ import annotations

import numbers

import numpy as np

LARGE_EXTENT_M = 1.0   # references wider than this get a note when they use relative scales
MAX_OBJECT_SPAN_M = 1000.0   # wider than this, an input's object is not in metres (or K is not in pixels)


def is_finite_number(value) -> bool:
    """A finite real number, not a bool."""
    return not isinstance(value, bool) and isinstance(value, numbers.Real) and bool(np.isfinite(value))


def check_metric_options(options, names) -> None:
    """Raise ValueError unless each ``options.<name>`` is None or a positive finite number (m)."""
    for name in names:
        value = getattr(options, name)
        if value is None:
            continue
        if not is_finite_number(value) or value <= 0:
            raise ValueError(f"{name}: expected None or a positive length in metres, got {value!r}")


def resolve_lengths(options, extent: float, names) -> tuple[dict, dict]:
    """Lengths (m) of ``names`` from ``options`` (``<name>`` metres or ``<name>_rel`` x ``extent``).

    options: a backend's Options with fields ``<name>`` (float | None) and ``<name>_rel``;
    extent: the reference's robust diameter (m). Returns (lengths {name: metres}, info dict for
    ``res.info["scale"]``, see the module docstring)."""
    lengths, sources = {}, {}
    for name in names:
        metric = getattr(options, name)
        if metric is not None:
            lengths[name], sources[name] = float(metric), "metric"
        else:
            lengths[name], sources[name] = float(getattr(options, f"{name}_rel")) * float(extent), "relative"
    info = {"extent": float(extent), "source": sources[names[0]] if names else "relative", **lengths,
            "sources": sources}
    relative = [n for n in names if sources[n] == "relative"]
    if extent > LARGE_EXTENT_M and relative:
        info["note"] = (f"the reference is {extent:.2f} m across and {', '.join(relative)} follow(s) it "
                        f"({', '.join(f'{n} = {lengths[n]:.3g} m' for n in relative)}); "
                        "; for scenes pass metric values (metres)"
                        + (", e.g. voxel=0.025" if relative[0] == "voxel" else ""))
    return lengths, info
