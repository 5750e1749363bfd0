import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from regtool.cli import main
from regtool.demo import format_table, register_samples, sample_dir, write_figure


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


def _register_args(folder, extra=()):
    args = ["register", "--out", str(folder / "res.json"), *extra]
    for side, name in (("query", "q"), ("ref", "r")):
        args += [f"--{side}-rgb", str(folder / f"{name}_rgb.png"), f"--{side}-depth", str(folder / f"{name}_depth.png"),
                 f"--{side}-mask", str(folder / f"{name}_mask.png"), f"--{side}-K", str(folder / f"{name}_camera.json")]
    return args


@pytest.fixture()
def captured_register(monkeypatch, sample_pair):
    """regtool.register replaced by a recorder of its arguments that returns one real (fast) result."""
    import regtool

    result = regtool.register(sample_pair.query, sample_pair.ref, method="fpfh_fgr")
    calls = []

    def fake(query, ref, **kwargs):
        calls.append({"query": query, "ref": ref, **kwargs})
        return result

    monkeypatch.setattr(regtool, "register", fake)
    return calls


def test_register_command_passes_backend_options_weights_and_device_to_the_method(tmp_path, sample_pair,
                                                                                  captured_register):
    _write_view(tmp_path, "q", sample_pair.query)
    _write_view(tmp_path, "r", sample_pair.ref)
    extra = ["--method", "cvsi", "--options", '{"cvsi": {"pool": null, "stop_above": 0.5}}',
             "--weights", "my_weights.pt", "--device", "cpu", "--seed", "3"]
    assert main(_register_args(tmp_path, extra)) == 0
    (call,) = captured_register
    assert call["method"] == "cvsi" and call["seed"] == 3
    assert {k: call[k] for k in ("pool", "stop_above", "weights", "device")} == \
        {"pool": None, "stop_above": 0.5, "weights": "my_weights.pt", "device": "cpu"}


def test_register_command_with_several_methods_gives_each_its_own_options(tmp_path, sample_pair, captured_register):
    _write_view(tmp_path, "q", sample_pair.query)
    _write_view(tmp_path, "r", sample_pair.ref)
    extra = ["--method", "ppf_icp,vfm_fpfh", "--options", '{"ppf_icp": {"voxel_rel": 0.06}}', "--device", "cpu"]
    assert main(_register_args(tmp_path, extra)) == 0
    (call,) = captured_register
    assert call["method"] == ["ppf_icp", "vfm_fpfh"]
    assert call["ppf_icp"] == {"voxel_rel": 0.06} and call["vfm_fpfh"] == {"device": "cpu"}   # ppf_icp has no device


def test_register_command_takes_a_depth_scale_per_view(tmp_path, sample_pair, captured_register):
    """The reference's depth written in 0.1 mm units, the query's in mm, neither camera.json with a
    depth_scale: --depth-scale sets the query's, --ref-depth-scale overrides it for the reference."""
    _write_view(tmp_path, "q", sample_pair.query)
    _write_view(tmp_path, "r", sample_pair.ref)
    ref = sample_pair.ref
    cv2.imwrite(str(tmp_path / "r_depth.png"), np.round(ref.depth_m * 10000).astype(np.uint16))
    for name, obs in (("q", sample_pair.query), ("r", ref)):
        (tmp_path / f"{name}_camera.json").write_text(json.dumps({"cam_K": obs.K.ravel().tolist()}))
    extra = ["--method", "fpfh_fgr", "--depth-scale", "0.001", "--ref-depth-scale", "0.0001"]
    assert main(_register_args(tmp_path, extra)) == 0
    (call,) = captured_register
    assert call["query"].depth_scale == 0.001 and call["ref"].depth_scale == 0.0001
    for obs, truth in ((call["query"], sample_pair.query), (call["ref"], ref)):
        inside = truth.valid_depth() & obs.valid_depth()
        assert np.abs(obs.depth_m[inside] - truth.depth_m[inside]).max() < 1e-3   # metres, both views


@pytest.mark.parametrize("extra,message", [
    (["--method", "fpfh_fgr", "--options", "{not json"], "--options: not valid JSON"),
    (["--method", "fpfh_fgr", "--options", '{"ppf": {"voxel_rel": 0.04}}'], "which --method does not run"),
    (["--method", "fpfh_fgr", "--options", '{"fpfh_fgr": 3}'], '--options: expected {"method"'),
    (["--method", "fpfh_fgr", "--weights", "b0"], "unknown option(s) ['weights']"),
    (["--method", "fpfh_fgr,ppf", "--weights", "b0"], "--weights: none of the methods"),
])
def test_register_command_rejects_bad_options_with_exit_code_2(tmp_path, sample_pair, capsys, extra, message):
    _write_view(tmp_path, "q", sample_pair.query)
    _write_view(tmp_path, "r", sample_pair.ref)
    assert main(_register_args(tmp_path, extra)) == 2
    assert message in capsys.readouterr().err


def test_methods_command_lists_the_contract_methods():
    out = subprocess.run([sys.executable, "-m", "regtool", "methods"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0
    names = set(out.stdout.split())
    assert {"cvsi", "fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp", "icp", "vfm_fpfh"} <= names


def test_demo_registers_the_samples_and_writes_overlays(tmp_path):
    rows = register_samples(methods=["fpfh_ransac"], out=tmp_path)
    assert [r["kind"] for r in rows] == ["real"] * 4 + ["rendered"] * 6     # the real pairs first
    assert all(np.isfinite(r["re_deg"]) and 0 <= r["ar"] <= 1 for r in rows)
    assert len(list(tmp_path.glob("*_fpfh_ransac.png"))) == 10
    assert len(list(tmp_path.glob("*_fpfh_ransac_matches.png"))) == 10
    table = format_table(rows)
    assert "| fpfh_ransac | real | 4 |" in table and "| fpfh_ransac | rendered | 6 |" in table
    figure = write_figure(rows, tmp_path / "figure.jpg", tile_px=120, per_row=5)
    assert cv2.imread(str(figure)).shape == (240, 600, 3)     # 10 tiles of 120 px, 5 a row


def test_demo_command_runs_through_the_cli(tmp_path, capsys):
    assert main(["demo", "--methods", "fpfh_ransac", "--out", str(tmp_path), "--figure", str(tmp_path / "f.jpg")]) == 0
    out = capsys.readouterr().out
    assert "| fpfh_ransac | real | 4 |" in out and "| fpfh_ransac | rendered | 6 |" in out
    assert (tmp_path / "f.jpg").is_file()


def test_version_flag_prints_the_package_version(capsys):
    import regtool

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"regtool {regtool.__version__}"


def test_demo_quick_registers_the_packaged_pairs_with_two_methods(tmp_path, capsys):
    assert main(["demo", "--quick", "--methods", "fpfh_ransac", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| fpfh_ransac | real | 1 |" in out and "| fpfh_ransac | rendered | 2 |" in out
    assert len(list(tmp_path.glob("*_fpfh_ransac.png"))) == 3


def test_demo_quick_defaults_to_the_model_and_fpfh_ransac():
    from regtool.demo import QUICK_METHODS

    assert QUICK_METHODS == ("cvsi", "fpfh_ransac")
