"""Backend registry: name -> backend class. A new backend is one class in one file:

    @register_backend("my_method")
    class MyBackend(Backend):
        @dataclass
        class Options:
            voxel_rel: float = 0.04
        def estimate(self, query, ref, seed): ...   # -> BackendOutput
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from regtool.errors import InputError

_REGISTRY: dict[str, type] = {}
_INSTANCES: dict[tuple, object] = {}


class BackendFailure(Exception):
    """Raised by a backend that cannot find a pose; the message becomes info["failure"]."""


@dataclass
class BackendOutput:
    """What a backend returns. transformation (4, 4) T_ref_from_query; query_points/ref_points
    (N, 3) metres the matched samples; correspondences (K, 2) int64 into them; confidence [0, 1]."""

    transformation: np.ndarray
    query_points: np.ndarray
    ref_points: np.ndarray
    correspondences: np.ndarray
    confidence: float
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


class Backend:
    """Base class. Subclasses define ``Options`` (a dataclass) and ``estimate``."""

    name: str = ""
    needs_image: bool = False   # needs rgb + pixels (image-backbone methods)

    @dataclass
    class Options:
        pass

    def __init__(self, options):
        self.options = options

    def estimate(self, query, ref, seed: int) -> BackendOutput:  # pragma: no cover - interface
        raise NotImplementedError


def register_backend(name: str):
    """Class decorator adding a backend under ``name`` (replacing any earlier one)."""

    def wrap(cls):
        cls.name = name
        _REGISTRY[name] = cls
        _INSTANCES.clear()
        return cls

    return wrap


def _load_builtin():
    # Importing the modules registers their backends.
    import importlib

    for module in ("fpfh", "ppf", "icp", "vfm_fpfh", "cvsi", "auto", "open3d_reference"):
        try:
            importlib.import_module(f"regtool.backends.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"regtool.backends.{module}":
                raise


def available_backends() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def get_backend_class(name: str) -> type:
    _load_builtin()
    if not isinstance(name, str) or name not in _REGISTRY:
        raise InputError(f"method: unknown method {name!r}; available: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def make_options(cls: type, options: dict):
    """Build ``cls.Options`` from keyword options; unknown names are an InputError."""
    valid = {f.name: f for f in dataclasses.fields(cls.Options)}
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise InputError(f"options: unknown option(s) {unknown} for method {cls.name!r}; valid: {sorted(valid)}")
    try:
        return cls.Options(**options)
    except (TypeError, ValueError) as exc:
        raise InputError(f"options for method {cls.name!r}: {exc}") from exc


def get_backend(name: str, options: dict | None = None):
    """A (cached) backend instance for ``name`` with ``options``; models load once."""
    cls = get_backend_class(name)
    opts = make_options(cls, dict(options or {}))
    key = (name, repr(opts))
    if key not in _INSTANCES:
        if len(_INSTANCES) > 16:
            _INSTANCES.clear()
        _INSTANCES[key] = cls(opts)
    return _INSTANCES[key]
