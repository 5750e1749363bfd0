"""BOP writer/reader: round trips, hand-written scenes, unit conversions, clear errors; the CLI."""
import argparse
import json

import cv2
import numpy as np
import pytest

from regtool.data import bop, bop_writer
from regtool.data.pairs import object_pool, render_pair
from regtool.data.scene import SceneConfig
from regtool.errors import InputError
from regtool.geometry import make_transform, random_rotation

SMALL = SceneConfig(width=320, height=240)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    targets = object_pool("val", [0])
    pair = render_pair(0, "challenging", targets, object_pool("val", [1], detect_symmetry=False), 0, SMALL,
                       write_meshes=False)
    writer = bop_writer.BopWriter(root)
    writer.write_model(1, targets[0])
    entry = writer.write_pair(pair, 0, 1)
    writer.flush()
    (root / "pairs.json").write_text(json.dumps({"format": bop.PAIRS_FORMAT, "split": "test", "pairs": [entry]}))
    return root, pair, targets[0]


def test_writer_reader_round_trip_keeps_images_masks_poses_and_model(written):
    root, pair, asset = written
    (back,) = bop.read_pair_set(root)
    for a, b in ((pair.query, back.query), (pair.ref, back.ref)):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.depth_m, b.depth_m, atol=1e-9)
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_allclose(a.K, b.K)
    np.testing.assert_allclose(back.T_query_m2c, pair.T_query_m2c, atol=1e-9)
    np.testing.assert_allclose(back.T_ref_from_query, pair.T_ref_from_query, atol=1e-9)
    np.testing.assert_array_equal(back.query_visib_mask, pair.query_visib_mask)
    assert back.diameter == pytest.approx(asset.diameter, rel=1e-6)
    assert back.symmetries.shape == pair.symmetries.shape
    assert back.rotation_deg == pytest.approx(pair.rotation_deg)
    assert back.protocol == "challenging" and back.obj_id == asset.obj_id
    from regtool._o3d import o3d

    mesh = o3d.io.read_triangle_mesh(back.mesh_path)  # metres copy for VSD
    np.testing.assert_allclose(np.asarray(mesh.vertices), asset.vertices, atol=1e-6)


def test_written_files_use_bop_units_and_keys(written):
    root, pair, asset = written
    scene = root / "test" / "000001"
    cam = json.loads((scene / "scene_camera.json").read_text())["0"]
    gt = json.loads((scene / "scene_gt.json").read_text())["0"][0]
    info = json.loads((scene / "scene_gt_info.json").read_text())["0"][0]
    assert cam["depth_scale"] == pytest.approx(1.0)  # uint16 millimetres
    np.testing.assert_allclose(gt["cam_t_m2c"], pair.T_query_m2c[:3, 3] * 1000)
    assert info["visib_fract"] == pytest.approx(pair.meta["query_visib_fract"], abs=1e-6)
    assert info["px_count_visib"] == int(pair.query_visib_mask.sum())
    models_info = json.loads((root / "models" / "models_info.json").read_text())["1"]
    assert models_info["diameter"] == pytest.approx(asset.diameter * 1000)
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    assert {"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 1} in targets
    assert (scene / "mask" / "000000_000000.png").exists() and (scene / "mask_visib" / "000001_000000.png").exists()


def _hand_written_scene(root, depth_scale_mm=0.1):
    """A 40x30 YCB-V-like scene: one image, a square object 0.5 m away, depth in 0.1 mm units."""
    scene = root / "test" / "000048"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    depth = np.zeros((30, 40), np.uint16)
    depth[10:20, 10:30] = 5000  # 5000 x 0.1 mm = 0.5 m
    mask = np.zeros((30, 40), np.uint8)
    mask[10:20, 10:30] = 255
    cv2.imwrite(str(scene / "rgb" / "000001.png"), np.full((30, 40, 3), 128, np.uint8))
    cv2.imwrite(str(scene / "depth" / "000001.png"), depth)
    cv2.imwrite(str(scene / "mask_visib" / "000001_000000.png"), mask)
    (scene / "scene_camera.json").write_text(json.dumps(
        {"1": {"cam_K": [100.0, 0, 20, 0, 100.0, 15, 0, 0, 1], "depth_scale": depth_scale_mm}}))
    (scene / "scene_gt.json").write_text(json.dumps(
        {"1": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [10.0, -20.0, 500.0], "obj_id": 7}]}))
    (root / "models").mkdir()
    (root / "models" / "models_info.json").write_text(json.dumps({"7": {
        "diameter": 100.0, "min_x": -50, "min_y": -50, "min_z": -5, "size_x": 100, "size_y": 100, "size_z": 10,
        "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 20.0, 0, 0, 0, 1]],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 30.0]}]}}))
    return scene


def test_hand_written_scene_loads_with_per_image_depth_scale_and_mm_to_m(tmp_path):
    _hand_written_scene(tmp_path)
    obs, T, obj_id, visib = bop.load_instance(tmp_path, "test", 48, 1, 0)
    assert obj_id == 7 and visib.sum() == 200
    assert obs.depth_scale == pytest.approx(1e-4)
    assert obs.depth_m[15, 15] == pytest.approx(0.5)
    np.testing.assert_allclose(T[:3, 3], [0.01, -0.02, 0.5])
    info = bop.read_models_info(tmp_path)[7]
    assert info["diameter"] == pytest.approx(0.1)
    np.testing.assert_allclose(info["extents"], [0.1, 0.1, 0.01])
    assert info["symmetries_discrete"][0][2, 3] == pytest.approx(0.02)
    assert info["symmetries_continuous"][0]["offset"][2] == pytest.approx(0.03)


def test_missing_key_error_names_the_file_and_the_key(tmp_path):
    scene = _hand_written_scene(tmp_path)
    (scene / "scene_camera.json").write_text(json.dumps({"1": {"depth_scale": 1.0}}))
    with pytest.raises(InputError, match=r"scene_camera\.json.*cam_K"):
        bop.read_scene_camera(scene)
    (scene / "scene_gt.json").write_text(json.dumps({"1": [{"cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1], "obj_id": 1}]}))
    with pytest.raises(InputError, match=r"scene_gt\.json.*cam_R_m2c.*9"):
        bop.read_scene_gt(scene)


def test_invalid_or_missing_json_error_names_the_file(tmp_path):
    scene = _hand_written_scene(tmp_path)
    (scene / "scene_gt.json").write_text("{not json")
    with pytest.raises(InputError, match=r"scene_gt\.json is not valid JSON"):
        bop.read_scene_gt(scene)
    (scene / "scene_gt.json").unlink()
    with pytest.raises(InputError, match=r"scene_gt\.json does not exist"):
        bop.read_scene_gt(scene)
    (tmp_path / "pairs.json").write_text(json.dumps({"pairs": [{"obj_id": 7, "query": {"scene_id": 48, "im_id": 1}}]}))
    with pytest.raises(InputError, match=r"pairs\.json.*'ref'"):
        bop.read_pair_list(tmp_path / "pairs.json")


def test_protocols_built_from_a_bop_dataset_respect_the_angle_range(tmp_path):
    rng = np.random.default_rng(0)
    writer = bop_writer.BopWriter(tmp_path)
    targets = object_pool("val", [0])
    writer.write_model(1, targets[0])
    from regtool.data.render import SceneObject, render_scene

    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    for scene_id in (1, 2):
        for im_id in range(6):
            T = make_transform(random_rotation(rng), [0, 0, 0.3])
            v = render_scene([SceneObject(targets[0], T)], K, 160, 120)
            writer.add_image(scene_id, im_id, v.rgb, (v.depth_m * 1000).astype(np.uint16), 0.001, K,
                             [{"obj_id": 1, "T_m2c": T, "mask": v.mask_amodal, "mask_visib": v.mask_visib}])
    writer.flush()
    data = bop.bop_protocol_pairs(tmp_path, "challenging", n_pairs=3, seed=0, min_visib=0.0, min_pixels=50)
    assert len(data["pairs"]) >= 1
    for p in data["pairs"]:
        assert 60 <= p["rotation_deg"] <= 90 and p["query"]["scene_id"] != p["ref"]["scene_id"]
    pairs = bop.read_pair_set(tmp_path, pair_list=tmp_path / "regtool_pairs" / "pairs_challenging_0.json")
    assert pairs[0].query.mask.sum() > pairs[0].query_visib_mask.sum()


def test_render_cli_writes_a_resumable_set_that_load_pairs_reads(tmp_path):
    from regtool.data import cli
    from regtool.data.pairs import load_pairs

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--pairs", "2", "--protocol", "view-pairs", "--seed", "1",
                              "--objects", "2", "--width", "240", "--height", "180"])
    assert cli.run(args) == 0
    first = json.loads((tmp_path / "pairs.json").read_text())
    assert cli.run(args) == 0  # resume: nothing re-rendered, nothing duplicated
    assert json.loads((tmp_path / "pairs.json").read_text()) == first
    pairs = load_pairs(tmp_path)
    assert [p.pair_id for p in pairs] == ["view-pairs_1_000000", "view-pairs_1_000001"]
    assert pairs[0].query.depth.shape == (180, 240)


def test_rounded_bop_rotations_are_projected_once_and_their_deviation_recorded(tmp_path):
    """LM-O-like ground truth: cam_R_m2c rounded so that |R R^T - I| reaches 2e-3. The reader
    returns the nearest rotation (which the strict user-pose check and the metrics accept) and
    records the deviation; the strict check still rejects the file's matrix from a user."""
    from scipy.spatial.transform import Rotation

    from regtool.eval import metrics
    from regtool.geometry.se3 import check_transform, orthonormality_error

    scene = _hand_written_scene(tmp_path)
    R_true = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    R_file = R_true * (1.0 + 1e-3)          # a uniform 1e-3 scale: |R R^T - I| = 2e-3
    (scene / "scene_gt.json").write_text(json.dumps(
        {"1": [{"cam_R_m2c": R_file.reshape(-1).tolist(), "cam_t_m2c": [10.0, -20.0, 500.0], "obj_id": 7}]}))
    bop._scene_cache.cache_clear()
    gt = bop.read_scene_gt(scene)[1][0]
    assert gt["R_deviation"] == pytest.approx(orthonormality_error(R_file)) and gt["R_deviation"] > 1.9e-3
    np.testing.assert_allclose(gt["T_m2c"][:3, :3], R_true, atol=1e-12)
    check_transform(gt["T_m2c"])             # passes
    T_file = gt["T_m2c"].copy()
    T_file[:3, :3] = R_file
    with pytest.raises(InputError):
        check_transform(T_file)
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
    assert metrics.add(gt["T_m2c"], gt["T_m2c"], pts) == 0.0
    bop._scene_cache.cache_clear()


def test_project_to_rotation_keeps_rotations_and_translation():
    from regtool.geometry.se3 import make_transform, project_to_rotation, random_rotation

    T = make_transform(random_rotation(np.random.default_rng(1)), [1.0, 2.0, 3.0])
    P, dev = project_to_rotation(T)
    np.testing.assert_allclose(P, T, atol=1e-12)
    assert dev < 1e-12
    with pytest.raises(InputError):
        project_to_rotation(np.full((4, 4), np.nan))


def test_jpeg_colour_round_trips_closely_and_depth_and_masks_exactly(tmp_path, written):
    """BopWriter(rgb_format="jpg") writes rgb/*.jpg (BOP's PBR convention), which the reader takes;
    depth and masks stay lossless PNG. A resumed run in the other format leaves one file per image."""
    _, pair, asset = written
    for fmt in ("jpg", "png"):
        writer = bop_writer.BopWriter(tmp_path, rgb_format=fmt)
        writer.write_model(1, asset)
        entry = writer.write_pair(pair, 0, 1)
        writer.flush()
        pair_list = {"format": bop.PAIRS_FORMAT, "split": "test", "pairs": [entry]}
        (tmp_path / "pairs.json").write_text(json.dumps(pair_list))
        (back,) = bop.read_pair_set(tmp_path)
        assert sorted(p.suffix for p in (tmp_path / "test" / "000001" / "rgb").iterdir()) == ["." + fmt] * 2
        for a, b in ((pair.query, back.query), (pair.ref, back.ref)):
            err = np.abs(a.rgb.astype(int) - b.rgb.astype(int))
            if fmt == "png":
                assert err.max() == 0
            else:
                assert 0 < err.mean() < 3 and a.rgb.shape == b.rgb.shape
            np.testing.assert_allclose(a.depth_m, b.depth_m, atol=1e-9)
            np.testing.assert_array_equal(a.mask, b.mask)
    with pytest.raises(InputError, match="rgb_format"):
        bop_writer.BopWriter(tmp_path, rgb_format="bmp")


def test_encoded_pair_stores_the_same_files_as_writing_the_pair(tmp_path, written):
    """The render workers encode pairs (encode_pair) and the writer stores the bytes (store_pair):
    the files and JSON are those of write_pair."""
    _, pair, asset = written

    def files(root):
        return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    entries = []
    for name, store in (("direct", lambda w: w.write_pair(pair, 0, 1)),
                        ("encoded", lambda w: w.store_pair(bop_writer.encode_pair(pair), 0, 1))):
        writer = bop_writer.BopWriter(tmp_path / name)
        writer.write_model(1, asset)
        entries.append(store(writer))
        writer.flush()
    assert entries[0] == entries[1]
    assert files(tmp_path / "direct") == files(tmp_path / "encoded")
