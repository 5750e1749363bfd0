"""Backend registry: name -> backend class. A new backend is one class in one file:

    @register_backend("my_method")
    class MyBackend(Backend):
        @dataclass
        class Options:
            voxel_rel: float = 0.04
        def estimate(self, query, ref, seed): ...   # -> BackendOutput

A backend proposes candidate poses (``propose`` -> list of Candidate; by default its one
``estimate``); the selection stage (``regtool.pipeline``) verifies, refines and picks among them.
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


@dataclass
class Candidate:
    """One candidate pose of a backend: pose (4, 4) T_ref_from_query; source: its name in the
    selection ("fpfh_ransac", "learned_3", ...); output: the BackendOutput it comes from (its
    points, correspondences, info and the backend's own confidence)."""

    pose: np.ndarray
    source: str
    output: BackendOutput


class Backend:
    """Base class. Subclasses define ``Options`` (a dataclass) and ``estimate`` (one pose) or
    ``propose`` (several candidates)."""

    name: str = ""
    needs_image: bool = False   # needs rgb + pixels (image-backbone methods)
    # In cvsi's pool: every candidate of ``propose`` competes (several poses only the selection
    # can tell apart), not the first alone.
    pool_candidates: bool = False
    # Its candidates come refined under constraints of the backend's own that the selection's ICP
    # would drop: the selection leaves them as they are.
    refined_candidates: bool = False

    @dataclass
    class Options:
        pass

    def __init__(self, options):
        self.options = options

    def estimate(self, query, ref, seed: int) -> BackendOutput:  # pragma: no cover - interface
        raise NotImplementedError

    def side_work(self, query, ref, seed: int):
        """What another thread may compute before ``propose(query, ref, seed)`` runs, kept where
        ``propose`` finds it (``regtool.pipeline.run.SIDE_WORK``): a () -> None, or None for nothing."""
        return None

    def propose(self, query, ref, seed: int) -> list[Candidate]:
        """Candidate poses of PreparedViews query, ref: by default the one ``estimate`` returns
        (a BackendFailure propagates)."""
        out = self.estimate(query, ref, seed)
        return [Candidate(np.asarray(out.transformation, dtype=np.float64), self.name, out)]


def register_backend(name: str):
    """Class decorator adding a backend under ``name`` (replacing any earlier one)."""

    def wrap(cls):
        cls.name = name
        _REGISTRY[name] = cls
        for key in [k for k in _INSTANCES if k[0] == name]:   # instances of a replaced class
            del _INSTANCES[key]
        return cls

    return wrap


# built-in backend name -> module (in regtool.backends) that defines it. Modules load on first
# use of one of their names, so the classical methods never import torch (cvsi, vfm_fpfh do).
BUILTIN_BACKENDS = {
    "fpfh_ransac": "fpfh",
    "fpfh_fgr": "fpfh",
    "ppf": "ppf",
    "ppf_icp": "ppf",
    "icp": "icp",
    "vfm_fpfh": "vfm_fpfh",
    "support_turns": "support_turns",
    "cvsi": "cvsi",
    "auto": "auto",
    "open3d_reference": "open3d_reference",
    "open3d_reference_icp": "open3d_reference",
}


def _module_exists(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(f"regtool.backends.{module}") is not None


def _load_module(module: str) -> None:
    """Import regtool.backends.<module> (which registers its backends) without displacing a
    backend registered earlier under the same name (a user's own class wins)."""
    import importlib

    before = dict(_REGISTRY)
    importlib.import_module(f"regtool.backends.{module}")
    for name, cls in before.items():
        if _REGISTRY.get(name) is not cls:
            _REGISTRY[name] = cls
            _INSTANCES.clear()


def available_backends() -> list[str]:
    """Names of the registered backends and of the built-in ones that can load (nothing is imported)."""
    builtin = {name for name, module in BUILTIN_BACKENDS.items() if _module_exists(module)}
    return sorted(set(_REGISTRY) | builtin)


def get_backend_class(name: str) -> type:
    """The backend class registered as ``name``; a built-in one's module is imported on first use."""
    if isinstance(name, str) and name not in _REGISTRY and name in BUILTIN_BACKENDS:
        module = BUILTIN_BACKENDS[name]
        if _module_exists(module):
            _load_module(module)
    if not isinstance(name, str) or name not in _REGISTRY:
        raise InputError(f"method: unknown method {name!r}; available: {available_backends()}")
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
