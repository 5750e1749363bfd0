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


def test_the_version_has_one_source_for_the_package_the_command_and_setup_cfg():
    import configparser
    from pathlib import Path

    import regtool
    from regtool._version import __version__

    assert regtool.__version__ == __version__ and __version__.count(".") >= 2
    out = subprocess.run([sys.executable, "-m", "regtool", "--version"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == f"regtool {__version__}"
    setup_cfg = Path(__file__).resolve().parents[1] / "setup.cfg"
    cfg = configparser.ConfigParser()
    cfg.read(setup_cfg)
    assert cfg["metadata"]["version"] == "attr: regtool._version.__version__"


def _run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_import_regtool_loads_neither_torch_nor_numpy():
    out = _run_python("import sys, regtool; regtool.__version__; "
                      "print(sorted(m for m in ('torch', 'timm', 'numpy', 'open3d') if m in sys.modules))")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_classical_methods_and_the_register_command_never_import_torch_or_timm(tmp_path):
    """register() with every classical method on a packaged sample pair, methods(), and the
    ``regtool register`` command, all in one fresh interpreter: torch and timm stay unloaded."""
    code = f"""
import sys, json
import cv2, numpy as np
import regtool
from regtool.data.pairs import load_pairs
from regtool.demo import bundled_samples
from regtool.cli import main
pair = load_pairs(bundled_samples())[0]
assert 'cvsi' in regtool.methods()
for method in ("fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp", "icp"):
    res = regtool.register(pair.query, pair.ref, method=method)
    assert np.all(np.isfinite(res.transformation)), method
args = ["register", "--method", "fpfh_ransac", "--out", r"{tmp_path}/res.json"]
for side, obs in (("query", pair.query), ("ref", pair.ref)):
    cv2.imwrite(r"{tmp_path}/" + side + "_depth.png", np.round(obs.depth_m * 1000).astype(np.uint16))
    cv2.imwrite(r"{tmp_path}/" + side + "_mask.png", obs.mask.astype(np.uint8) * 255)
    args += ["--" + side + "-depth", r"{tmp_path}/" + side + "_depth.png", "--" + side + "-mask",
             r"{tmp_path}/" + side + "_mask.png", "--" + side + "-K", ",".join(map(str, obs.K.ravel()))]
assert main(args) == 0
print(sorted(m for m in ("torch", "timm") if m in sys.modules))
"""
    out = _run_python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_the_learned_backend_still_loads_on_demand():
    from regtool.backends.registry import get_backend_class

    assert get_backend_class("cvsi").name == "cvsi"


def test_a_backend_registered_before_first_use_keeps_its_name():
    """Loading a built-in module lazily never displaces a class registered earlier under its name."""
    code = """
from dataclasses import dataclass
from regtool.backends.registry import Backend, get_backend_class, register_backend
@register_backend("fpfh_ransac")
class Mine(Backend):
    @dataclass
    class Options:
        pass
assert get_backend_class("fpfh_fgr").name == "fpfh_fgr"     # imports regtool.backends.fpfh
assert get_backend_class("fpfh_ransac") is Mine
print("ok")
"""
    out = _run_python(code)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_the_packaged_samples_are_data_samples_pairs():
    """regtool/samples (shipped in the wheel) holds two pairs of the checkout's data_samples/:
    identical images, masks, intrinsics and poses, one pair of each protocol, about a megabyte."""
    from pathlib import Path

    import numpy as np

    from regtool.data.pairs import load_pairs
    from regtool.demo import bundled_samples

    checkout = Path(__file__).resolve().parents[1] / "data_samples"
    full = {p.pair_id: p for p in load_pairs(checkout)}
    packaged = load_pairs(bundled_samples())
    assert len(packaged) == 2 and {p.protocol for p in packaged} == {"view-pairs", "challenging"}
    for pair in packaged:
        original = full[pair.pair_id]
        for a, b in ((pair.query, original.query), (pair.ref, original.ref)):
            for field in ("rgb", "depth", "mask", "K"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        np.testing.assert_array_equal(pair.T_query_m2c, original.T_query_m2c)
        np.testing.assert_array_equal(pair.T_ref_m2c, original.T_ref_m2c)
        assert pair.diameter == original.diameter and pair.rotation_deg == original.rotation_deg
    size = sum(f.stat().st_size for f in bundled_samples().rglob("*") if f.is_file() and "real" not in f.parts)
    assert size < 1_200_000


def test_the_packaged_real_pairs_are_copies_of_data_samples_real():
    """regtool/samples/real (shipped in the wheel): frames byte-identical to data_samples/real/ycbv_pairs,
    the same objects and poses, meshes identical to ycbv_000629's; about 3 MB."""
    import json
    from pathlib import Path

    from regtool.data.pairs import load_pairs
    from regtool.demo import real_samples

    checkout = Path(__file__).resolve().parents[1] / "data_samples" / "real"
    packaged = real_samples()
    files = [f for f in packaged.rglob("*") if f.is_file() and f.suffix in (".png", ".ply", ".xyz")]
    assert len(files) == 15          # 3 frames: rgb, depth, 1-2 masks; 2 meshes, 2 point sets
    for f in files:
        rel = f.relative_to(packaged)
        original = checkout / ("ycbv_000629" if rel.parts[0] == "models" else "ycbv_pairs") / rel
        assert f.read_bytes() == original.read_bytes(), rel
    for frame in ("0001_000001", "0002_000020", "0050_000001"):
        mine = json.loads((packaged / frame / "scene.json").read_text())
        theirs = {o["name"]: o for o in json.loads((checkout / "ycbv_pairs" / frame / "scene.json").read_text())["objects"]}
        assert mine["K"] == json.loads((checkout / "ycbv_pairs" / frame / "scene.json").read_text())["K"]
        for o in mine["objects"]:
            assert o["T_model_to_camera"] == theirs[o["name"]]["T_model_to_camera"]
    pairs = load_pairs(packaged)
    assert [round(p.rotation_deg) for p in pairs] == [48, 48, 146, 180]
    assert sum(f.stat().st_size for f in packaged.rglob("*") if f.is_file()) < 3_300_000


def test_the_constraints_pin_every_declared_dependency():
    """constraints.txt (the versions README's figures were measured with) pins each package that
    setup.cfg's install and test extra name, so that installing with it fixes all of them."""
    import configparser
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cfg = configparser.ConfigParser()
    cfg.read(root / "setup.cfg")
    declared = cfg["options"]["install_requires"].split() + cfg["options.extras_require"]["test"].split()

    def name(requirement: str) -> str:
        return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")

    pinned = {}
    for line in (root / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            package, _, version = line.partition("==")
            pinned[name(package)] = version
    missing = sorted(name(r) for r in declared if not pinned.get(name(r)))
    assert not missing, f"constraints.txt pins no version of {missing}"
