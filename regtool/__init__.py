"""regtool: RGB-D registration for single-reference unseen-object 6D pose estimation.

The public names below load on first use (PEP 562), so ``import regtool`` stays cheap: numpy,
scipy and Open3D load with ``regtool.register``, torch and timm only with the learned backends.
"""
from regtool._version import __version__

# public name -> module defining it
_PUBLIC = {
    "InputError": "regtool.errors",
    "Observation": "regtool.observation",
    "Reference": "regtool.reference",
    "RegistrationResult": "regtool.result",
    "absolute_pose": "regtool.api",
    "methods": "regtool.api",
    "prepare_reference": "regtool.reference",
    "register": "regtool.api",
    "register_many": "regtool.api",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    module_name = _PUBLIC.get(name)
    if module_name is None:
        raise AttributeError(f"module 'regtool' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module_name), name)
    globals()[name] = value   # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))
