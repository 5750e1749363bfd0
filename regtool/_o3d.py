"""Import Open3D safely on machines without the system libusb.

Open3D's wheel links against ``libusb-1.0.so.0``. Fresh machines often lack it, and then
``import open3d`` fails. The PyPI package ``libusb-package`` ships that library; we load it into
the process (RTLD_GLOBAL) before importing open3d when the system copy is missing.
Every regtool module imports open3d as ``from regtool._o3d import o3d``.
"""
import ctypes
import ctypes.util


def _system_has_libusb() -> bool:
    try:
        ctypes.CDLL("libusb-1.0.so.0")
        return True
    except OSError:
        return False


def preload_libusb() -> str | None:
    """Load the bundled libusb when the system has none; return the path loaded, or None."""
    if _system_has_libusb():
        return None
    try:
        import libusb_package
    except ImportError:  # pragma: no cover - declared dependency
        return None
    path = libusb_package.get_library_path()
    if path is None:
        return None
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    return str(path)


preload_libusb()
import open3d as o3d  # noqa: E402

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

__all__ = ["o3d", "preload_libusb"]
