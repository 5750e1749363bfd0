import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from regtool.cli import main
from regtool.demo import format_table, register_samples, sample_dir


def _write_view(folder, name, obs):
    cv2.imwrite(str(folder / f"{name}_rgb.png"), cv2.cvtColor(obs.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / f"{name}_depth.png"), np.round(obs.depth_m * 1000).astype(np.uint16))
    cv2.imwrite(str(folder / f"{name}_mask.png"), obs.mask.astype(np.uint8) * 255)
    (folder / f"{name}_camera.json").write_text(json.dumps({"cam_K": obs.K.ravel().tolist(), "depth_scale": 1.0}))


@pytest.fixture(scope="module")
def sample_pair():
    from regtool.data.pairs import load_pairs

    return load_pairs(sample_dir())[0]


def test_register_command_writes_a_json_result_and_an_overlay(tmp_path, sample_pair):
    _write_view(tmp_path, "q", sample_pair.query)
    _write_view(tmp_path, "r", sample_pair.ref)
    args = ["register", "--method", "fpfh_ransac", "--refine", "point_to_plane",
            "--out", str(tmp_path / "res.json"), "--viz", str(tmp_path / "overlay.png")]
    for side, name in (("query", "q"), ("ref", "r")):
        args += [f"--{side}-rgb", str(tmp_path / f"{name}_rgb.png"), f"--{side}-depth", str(tmp_path / f"{name}_depth.png"),
                 f"--{side}-mask", str(tmp_path / f"{name}_mask.png"), f"--{side}-K", str(tmp_path / f"{name}_camera.json")]
    assert main(args) == 0
    res = json.loads((tmp_path / "res.json").read_text())
    T = np.array(res["transformation"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert res["method"] == "fpfh_ransac"
    assert cv2.imread(str(tmp_path / "overlay.png")).shape[:2] == sample_pair.query.depth.shape


def test_register_command_reports_bad_input_with_exit_code_2(tmp_path, capsys):
    code = main(["register", "--query-depth", str(tmp_path / "missing.png"), "--query-K", "500,500,320,240",
                 "--ref-depth", str(tmp_path / "missing.png"), "--ref-K", "500,500,320,240", "--method", "fpfh_ransac"])
    assert code == 2
    assert "does not exist" in capsys.readouterr().err


def test_methods_command_lists_the_contract_methods():
    out = subprocess.run([sys.executable, "-m", "regtool", "methods"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0
    names = set(out.stdout.split())
    assert {"cvsi", "fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp", "icp", "vfm_fpfh"} <= names


def test_demo_registers_the_samples_and_writes_overlays(tmp_path):
    rows = register_samples(methods=["fpfh_ransac"], out=tmp_path)
    assert len(rows) == 6
    assert all(np.isfinite(r["re_deg"]) and 0 <= r["ar"] <= 1 for r in rows)
    assert len(list(tmp_path.glob("*_fpfh_ransac.png"))) == 6
    assert len(list(tmp_path.glob("*_fpfh_ransac_matches.png"))) == 6
    assert "fpfh_ransac" in format_table(rows)


def test_demo_command_runs_through_the_cli(tmp_path, capsys):
    assert main(["demo", "--methods", "fpfh_ransac", "--out", str(tmp_path)]) == 0
    assert "| fpfh_ransac | 6 |" in capsys.readouterr().out


def test_version_flag_prints_the_package_version(capsys):
    import regtool

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"regtool {regtool.__version__}"


def test_demo_quick_registers_the_packaged_pairs_with_two_methods(tmp_path, capsys):
    assert main(["demo", "--quick", "--methods", "fpfh_ransac", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| fpfh_ransac | 2 |" in out
    assert len(list(tmp_path.glob("*_fpfh_ransac.png"))) == 2


def test_demo_quick_defaults_to_the_model_and_fpfh_ransac():
    from regtool.demo import QUICK_METHODS

    assert QUICK_METHODS == ("cvsi", "fpfh_ransac")
