"""Registration backends: one file per backend, looked up by name through the registry."""
from regtool.backends.registry import (
    Backend,
    BackendFailure,
    BackendOutput,
    Candidate,
    available_backends,
    get_backend,
    register_backend,
)

__all__ = ["Backend", "BackendFailure", "BackendOutput", "Candidate", "available_backends", "get_backend",
           "register_backend"]
