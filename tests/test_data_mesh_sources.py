"""User meshes (PLY/OBJ, BOP models/ in mm) and pybullet_data meshes."""
import json

import numpy as np
import pytest

from regtool._o3d import o3d
from regtool.data.mesh_sources import load_mesh, load_mesh_folder, pybullet_meshes
from regtool.errors import InputError


def _write_box_mm(path, colored=True):
    box = o3d.geometry.TriangleMesh.create_box(80.0, 50.0, 30.0)
    box.translate([-40.0, -25.0, -15.0])
    if colored:
        box.vertex_colors = o3d.utility.Vector3dVector(np.tile([0.2, 0.4, 0.6], (8, 1)))
    o3d.io.write_triangle_mesh(str(path), box)


def test_bop_models_folder_is_read_in_millimetres_with_its_symmetries(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    _write_box_mm(models / "obj_000003.ply")
    flip = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]
    (models / "models_info.json").write_text(json.dumps({"3": {"diameter": 98.99, "symmetries_discrete": [flip]}}))
    (asset,) = load_mesh_folder(models)
    np.testing.assert_allclose(asset.extents, [0.08, 0.05, 0.03], atol=1e-9)
    assert asset.mode == "vertex" and len(asset.symmetries_discrete) == 1
    assert asset.diameter == pytest.approx(np.sqrt(0.08 ** 2 + 0.05 ** 2 + 0.03 ** 2))


def test_untextured_user_mesh_gets_a_triplanar_texture_and_detected_symmetry(tmp_path):
    _write_box_mm(tmp_path / "box.ply", colored=False)
    asset = load_mesh(tmp_path / "box.ply", units="auto", detect_symmetry=True)  # 80 > 2: taken as mm
    assert asset.extents.max() == pytest.approx(0.08)
    assert asset.mode == "triplanar"
    cols = asset.albedo(np.arange(12), np.full((12, 2), 1 / 3))
    assert cols.std(0).max() > 0.01  # not a single-colour blob
    # the texture breaks the box's geometric symmetry, so none is written
    assert asset.symmetries_discrete == [] and asset.symmetries_continuous == []


def test_missing_or_empty_mesh_raises_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_mesh(tmp_path / "nope.ply")
    with pytest.raises(InputError, match="no .ply or .obj"):
        load_mesh_folder(tmp_path)


def test_pybullet_meshes_are_scaled_to_object_sizes_and_textured():
    train = pybullet_meshes("train", n_random=1, textured=False, detect_symmetry=False)
    val = pybullet_meshes("val", n_random=1, textured=True, detect_symmetry=False)
    assert {a.obj_id for a in train}.isdisjoint({a.obj_id for a in val})
    for a in train + val:
        assert 0.03 - 1e-9 <= a.extents.max() <= 0.30 + 1e-9
        assert a.mode in ("texture", "triplanar")
    assert any(a.mode == "texture" for a in val)  # e.g. the duck keeps its own texture
