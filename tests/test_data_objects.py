"""Procedural objects, splits and symmetry detection."""
import numpy as np
import pytest

from regtool._o3d import o3d
from regtool.data import primitives as prim
from regtool.data.asset import MeshAsset
from regtool.data.objects import VALIDATION_SEED_OFFSET, object_seed, procedural_object
from regtool.data.symmetry import (detect_symmetries, rotation_about, symmetry_reduced_angle_deg,
                                   symmetry_transforms)
from regtool.data.textures import make_texture
from regtool.geometry import make_transform, transform_points


def _asset(part, **kw):
    return MeshAsset("t", part.vertices, part.triangles, **kw)


def test_same_seed_gives_the_same_object_and_other_seeds_differ():
    a, b = procedural_object(5), procedural_object(5)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.texture, b.texture)
    assert len(a.symmetries_discrete) == len(b.symmetries_discrete)
    c = procedural_object(6)
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)


@pytest.mark.parametrize("seed", range(0, 40, 3))
def test_procedural_objects_are_3_to_30_cm_and_centred(seed):
    a = procedural_object(seed, detect_symmetry=False)
    assert 0.03 - 1e-9 <= a.extents.max() <= 0.30 + 1e-9
    np.testing.assert_allclose((a.vertices.max(0) + a.vertices.min(0)) / 2, 0, atol=1e-9)
    assert a.texture.min() >= 0 and a.texture.max() <= 1 and a.triangle_uvs.shape == (len(a.triangles), 3, 2)


def test_validation_seeds_never_overlap_training_seeds():
    assert object_seed("val", 0) == VALIDATION_SEED_OFFSET
    assert object_seed("train", VALIDATION_SEED_OFFSET - 1) < object_seed("val", 0)
    with pytest.raises(ValueError):
        object_seed("train", VALIDATION_SEED_OFFSET)
    assert procedural_object(object_seed("val", 3), detect_symmetry=False).meta["split"] == "val"


def test_plain_cylinder_has_a_continuous_axis_and_a_flip():
    disc, cont = detect_symmetries(_asset(prim.cylinder(0.04, 0.12)))
    assert len(cont) == 1
    np.testing.assert_allclose(np.abs(cont[0]["axis"]), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(cont[0]["offset"], 0, atol=1e-6)
    assert len(disc) == 1  # the 180-degree flip about an axis perpendicular to z
    R = disc[0][:3, :3]
    assert np.isclose(np.trace(R), -1, atol=1e-6) and np.isclose(R[2, 2], -1, atol=1e-6)


def test_box_with_distinct_sides_has_the_three_half_turns():
    disc, cont = detect_symmetries(_asset(prim.box(0.1, 0.06, 0.03)))
    assert cont == []
    diag = sorted(tuple(np.round(np.diag(S[:3, :3])).astype(int)) for S in disc)
    assert diag == [(-1, -1, 1), (-1, 1, -1), (1, -1, -1)]


def test_cube_has_the_24_element_rotation_group():
    disc, cont = detect_symmetries(_asset(prim.box(0.05, 0.05, 0.05)))
    assert cont == [] and len(disc) == 23


def test_texture_breaks_symmetry_and_then_none_is_written():
    part = prim.cylinder(0.04, 0.12)
    tex = make_texture(np.random.default_rng(0), "noise", 64)
    asset = _asset(part, mode="texture", triangle_uvs=part.uvs[part.triangles].astype(np.float32), texture=tex)
    assert detect_symmetries(asset) == ([], [])
    # a texture that depends only on the height keeps the continuous symmetry
    bands = make_texture(np.random.default_rng(0), "bands", 64)
    asset = _asset(part, mode="texture", triangle_uvs=part.uvs[part.triangles].astype(np.float32), texture=bands)
    assert len(detect_symmetries(asset)[1]) == 1


def test_detected_symmetries_map_the_surface_onto_itself_about_an_off_centre_object():
    part = prim.box(0.08, 0.05, 0.03).transformed(make_transform(np.eye(3), [0.02, -0.01, 0.03]))
    asset = _asset(part)
    disc, cont = detect_symmetries(asset)
    assert len(disc) == 3
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(asset.vertices.astype(np.float32)),
                        o3d.core.Tensor(asset.triangles.astype(np.uint32)))
    pts = asset.sample_surface(500, np.random.default_rng(1))
    for S in symmetry_transforms(disc, cont):
        d = scene.compute_distance(o3d.core.Tensor(transform_points(S, pts).astype(np.float32))).numpy()
        assert d.max() < 1e-6


def test_symmetry_reduced_angle_ignores_rotation_about_a_continuous_axis():
    syms = symmetry_transforms([], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    T_q = make_transform(np.eye(3), [0, 0, 0.5])
    T_r = T_q @ rotation_about([0, 0, 1], np.radians(70), np.zeros(3))
    assert symmetry_reduced_angle_deg(T_q, T_r, syms) < 1.0
    T_r = T_q @ rotation_about([1, 0, 0], np.radians(40), np.zeros(3))
    assert symmetry_reduced_angle_deg(T_q, T_r, syms) == pytest.approx(40.0, abs=1e-6)
    assert symmetry_reduced_angle_deg(T_q, T_r, np.eye(4)[None]) == pytest.approx(40.0, abs=1e-6)


def test_symmetry_transforms_follow_bop_toolkit_discretisation():
    S = symmetry_transforms([np.diag([1.0, -1, -1, 1])], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    steps = int(np.ceil(np.pi / 0.01))
    assert S.shape == (2 * steps, 4, 4)
    np.testing.assert_allclose(S[0], np.eye(4))
