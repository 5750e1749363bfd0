import subprocess
import sys


def test_open3d_imports_in_a_fresh_interpreter_through_regtool():
    """regtool preloads the bundled libusb when the system has none, so open3d imports."""
    code = "import regtool._o3d as m; import open3d; print(open3d.__version__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_bundled_libusb_loads():
    import ctypes

    import libusb_package

    path = libusb_package.get_library_path()
    assert path is not None
    ctypes.CDLL(str(path))


def test_public_names_match_the_contract():
    import regtool

    for name in ("Observation", "register", "methods", "absolute_pose", "InputError", "RegistrationResult"):
        assert hasattr(regtool, name)
