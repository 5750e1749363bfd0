"""Renderer: depth against analytic geometry, masks against projected geometry, texture lookup."""
import numpy as np
import pytest

import regtool
from regtool._o3d import o3d
from regtool.data.asset import MeshAsset
from regtool.data.objects import procedural_object
from regtool.data.render import Lighting, Plane, SceneObject, render_depth, render_scene
from regtool.geometry import make_transform, random_rotation, transform_points
from regtool.preprocess import backproject

K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
W, H = 320, 240


def _rays(K, W, H):
    v, u = np.mgrid[0:H, 0:W]
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)


def _tilted_square(normal, offset, half=2.0):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    e1 = np.cross(n, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    c = n * offset
    verts = np.array([c + half * (a * e1 + b * e2) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                     o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])))


def test_plane_depth_equals_analytic_ray_plane_intersection():
    normal, offset = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0]), -0.7
    depth = render_depth(_tilted_square(normal, offset), np.eye(4), K, W, H)
    expected = offset / (_rays(K, W, H) @ normal)  # n . (z d) = offset, d = (x, y, 1)
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert (depth > 0).all()
    np.testing.assert_allclose(depth, expected, atol=1e-5)


def test_sphere_depth_equals_analytic_and_silhouette_matches():
    r, c = 0.05, np.array([0.01, -0.02, 0.5])
    mesh = o3d.geometry.TriangleMesh.create_sphere(r, resolution=120)
    depth = render_depth(mesh, make_transform(np.eye(3), c), K, W, H)
    d = _rays(K, W, H)
    dc, dd = d @ c, (d * d).sum(-1)
    disc = dc ** 2 - dd * (c @ c - r * r)
    inside = disc > 0
    z = np.where(inside, (dc - np.sqrt(np.clip(disc, 0, None))) / dd, 0)
    # away from grazing rays the inscribed tessellation is at most ~r(1 - cos(pi/120)) behind
    frontal = disc > (0.3 * r) ** 2 * dd
    err = depth[frontal] - z[frontal]
    assert frontal.sum() > 500
    assert err.min() > -1e-6 and err.max() < 2e-4
    # silhouette: rendered and analytic masks differ only on a one-pixel ring
    from scipy.ndimage import binary_dilation, binary_erosion

    hit = depth > 0
    ring = binary_dilation(inside) & ~binary_erosion(inside)
    assert not np.any((hit ^ inside) & ~ring)


def test_render_depth_is_zero_where_nothing_is_hit():
    mesh = o3d.geometry.TriangleMesh.create_box(0.02, 0.02, 0.02)
    depth = render_depth(mesh, make_transform(np.eye(3), [0, 0, -1.0]), K, W, H)  # behind the camera
    assert depth.shape == (H, W) and not depth.any()


def _scene(seed=3, with_occluder=True):
    rng = np.random.default_rng(seed)
    target = procedural_object(11, detect_symmetry=False)
    T = make_transform(random_rotation(rng), [0.0, 0.0, 0.45])
    objects = [SceneObject(target, T)]
    if with_occluder:
        box = o3d.geometry.TriangleMesh.create_box(0.03, 0.03, 0.03)
        occ = MeshAsset("occ", np.asarray(box.vertices) - 0.015, np.asarray(box.triangles))
        objects.append(SceneObject(occ, make_transform(np.eye(3), [0.01, 0.0, 0.3])))
    plane = Plane(normal=np.array([0, -0.5, -0.866]), offset=-0.6)
    return objects, plane, render_scene(objects, K, W, H, plane=plane, target=0)


def test_backprojected_target_pixels_lie_on_the_mesh_surface():
    objects, _, view = _scene()
    target = objects[0]
    pts_cam, _ = backproject(view.depth_m.astype(np.float64), K, view.mask_visib)
    pts_model = transform_points(np.linalg.inv(target.T_m2c), pts_cam)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(target.asset.vertices.astype(np.float32)),
                        o3d.core.Tensor(target.asset.triangles.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(pts_model.astype(np.float32))).numpy()
    assert len(dist) > 200
    assert dist.max() < 1e-4  # sub-millimetre (float32 ray parameter)


def test_masks_agree_with_projected_geometry():
    objects, _, view = _scene()
    alone = render_depth(objects[0].asset, objects[0].T_m2c, K, W, H)
    np.testing.assert_array_equal(view.mask_amodal, alone > 0)
    assert np.all(view.mask_amodal[view.mask_visib])
    np.testing.assert_allclose(view.depth_m[view.mask_visib], alone[view.mask_visib], atol=1e-6)
    hidden = view.mask_amodal & ~view.mask_visib
    assert hidden.sum() > 20, "the occluder should hide part of the target"
    assert np.all(view.depth_m[hidden] < alone[hidden])
    assert view.visib_fract == pytest.approx(view.mask_visib.sum() / view.mask_amodal.sum())
    # every projected vertex of the target falls inside the (1-px dilated) amodal mask
    from scipy.ndimage import binary_dilation

    vc = objects[0].asset.transformed_vertices(objects[0].T_m2c)
    uv = np.round(vc[:, :2] / vc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert binary_dilation(view.mask_amodal, iterations=1)[uv[ok, 1], uv[ok, 0]].all()


def test_plane_pixels_outside_objects_have_analytic_depth():
    _, plane, view = _scene()
    expected = plane.offset / (_rays(K, W, H) @ plane.normal)
    bg = view.labels == -1
    assert bg.sum() > 1000
    np.testing.assert_allclose(view.depth_m[bg], expected[bg], rtol=1e-5)


def test_texture_lookup_uses_barycentric_uvs_obj_convention():
    # a square facing the camera, u along +x; texture: left half red, right half blue,
    # top rows (v near 1) green-tinted: checks both axes of the UV convention
    verts = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    uv_v = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)  # image y down = model +y -> v decreases
    tex = np.zeros((64, 64, 3), np.float32)
    tex[:, :32, 0] = 1.0
    tex[:, 32:, 2] = 1.0
    tex[:16, :, 1] = 1.0  # top rows of the image = v close to 1
    asset = MeshAsset("quad", verts, tris, mode="texture", triangle_uvs=uv_v[tris].astype(np.float32), texture=tex)
    light = Lighting(ambient=1.0, directions=np.array([[0, 0, 1.0]]), intensities=np.array([0.0]), specular=0.0)
    view = render_scene([SceneObject(asset, make_transform(np.eye(3), [0, 0, 0.5]))], K, W, H, lighting=light)
    rgb = view.rgb.astype(int)
    # model x = -0.05 -> u = 0.25 (red); model y = -0.08 -> image top -> v = 0.9 (green)
    col_left = int(round(K[0, 2] - 0.05 / 0.5 * K[0, 0]))
    col_right = int(round(K[0, 2] + 0.05 / 0.5 * K[0, 0]))
    row_top = int(round(K[1, 2] - 0.08 / 0.5 * K[1, 1]))
    row_mid = int(round(K[1, 2]))
    assert tuple(rgb[row_mid, col_left]) == (255, 0, 0)
    assert tuple(rgb[row_mid, col_right]) == (0, 0, 255)
    assert tuple(rgb[row_top, col_left]) == (255, 255, 0)


# ------------------------------------------------------------------ speed-ups (issue 13)
def test_fast_mod2_equals_numpy_mod_bit_for_bit():
    from regtool.data.render import _mod2_inplace

    rng = np.random.default_rng(0)
    x = np.concatenate([(rng.standard_normal(200_000) * s).astype(np.float32) for s in (1e-3, 1.0, 30.0, 1e6)])
    edge = [0.0, -0.0, 2.0, -2.0, 4.0, -4.0, 1.9999999, -1.9999999, -1e-9, 1e-45, -1e-45, -1e-40,
            16777217.0, -16777215.0, 3.4e38, -3.4e38]
    x = np.concatenate([x, np.array(edge, np.float32)])
    y = x.copy()
    _mod2_inplace(y)
    expected = np.mod(x, 2.0)
    assert y.dtype == np.float32
    np.testing.assert_array_equal(y.view(np.int32), expected.view(np.int32))  # -0.0 vs 0.0 too
    assert ((y >= 0) & (y <= 2)).all()


def test_union_pixels_is_the_row_major_subsequence_of_the_bounding_box_grid():
    from regtool.data.render import pixel_grid, union_pixels

    rois = [(3, 2, 7, 5), (5, 4, 12, 9), (20, 1, 22, 3)]
    v, u = union_pixels(rois, 30, 12)
    gv, gu = pixel_grid((3, 1, 22, 9))  # the box around all three
    inside = np.zeros(len(gv), bool)
    for x0, y0, x1, y1 in rois:
        inside |= (gu >= x0) & (gu < x1) & (gv >= y0) & (gv < y1)
    np.testing.assert_array_equal(v, gv[inside])
    np.testing.assert_array_equal(u, gu[inside])
    assert len(v) == 4 * 3 + 7 * 5 - 2 * 1 + 2 * 2  # boxes 1 and 2 overlap in 2 x 1 pixels


def test_far_apart_objects_render_as_a_full_image_ray_cast():
    """Rays are cast only inside each object's image box: objects in opposite corners (the box
    around both spans the image) must give the depth and labels of casting every pixel."""
    a = procedural_object(11, detect_symmetry=False)
    b = procedural_object(12, detect_symmetry=False)
    from regtool.data.render import _box_corners, projected_roi, union_pixels

    Ta = make_transform(random_rotation(np.random.default_rng(1)), [-0.2 * 0.6, -0.15 * 0.6, 0.6])
    Tb = make_transform(random_rotation(np.random.default_rng(2)), [0.2 * 0.8, 0.15 * 0.8, 0.8])
    objects = [SceneObject(a, Ta), SceneObject(b, Tb)]
    rois = [projected_roi(_box_corners(o.asset.transformed_vertices(o.T_m2c)), K, W, H) for o in objects]
    x0, y0 = min(r[0] for r in rois), min(r[1] for r in rois)
    x1, y1 = max(r[2] for r in rois), max(r[3] for r in rois)
    assert len(union_pixels(rois, W, H)[0]) < 0.7 * (x1 - x0) * (y1 - y0)  # the case this tests
    view = render_scene(objects, K, W, H)
    scene = o3d.t.geometry.RaycastingScene()
    for o in objects:
        scene.add_triangles(o3d.core.Tensor(o.asset.transformed_vertices(o.T_m2c).astype(np.float32)),
                            o3d.core.Tensor(o.asset.triangles.astype(np.uint32)))
    rays = np.zeros((H, W, 6), np.float32)
    rays[..., 3:] = _rays(K, W, H)
    ans = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    t = ans["t_hit"].numpy().reshape(H, W)
    hit = np.isfinite(t)
    assert {0, 1} <= set(np.unique(view.labels)) and hit.sum() > 200
    np.testing.assert_array_equal(view.depth_m, np.where(hit, t, 0).astype(np.float32))
    gid = ans["geometry_ids"].numpy().reshape(H, W).astype(np.int64)
    np.testing.assert_array_equal(view.labels, np.where(hit, gid, -2))


def test_render_cli_default_workers_fork_only_for_enough_pairs(monkeypatch):
    """The default (None) forks one process per core only once there are AUTO_PAIRS_PER_WORKER
    pairs per process; an explicit count is kept (never more processes than pairs)."""
    import os

    from regtool.data import cli

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5}, raising=False)
    per = cli.AUTO_PAIRS_PER_WORKER
    assert cli._worker_count(None, per - 1) == 1
    assert cli._worker_count(None, 2 * per) == 2
    assert cli._worker_count(None, 100 * per) == 4          # at most 4
    assert cli._worker_count(0, 3) == 3 and cli._worker_count(0, 100) == 4
    assert cli._worker_count(1, 100) == 1 and cli._worker_count(3, 2) == 2


@pytest.mark.parametrize("flags, named", [(["--workers", "-1"], "--workers"), (["--objects", "0"], "--objects"),
                                          (["--pairs", "-2"], "--pairs"), (["--seed", "-5"], "--seed"),
                                          (["--width", "8"], "--width"), (["--height", "90"], "--height")])
def test_render_cli_rejects_counts_seeds_and_sizes_it_cannot_use(tmp_path, flags, named):
    import argparse

    from regtool.data import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    with pytest.raises(regtool.InputError, match=named):
        cli.run(parser.parse_args(["--out", str(tmp_path)] + flags))
    assert not (tmp_path / "pairs.json").exists()


def test_render_cli_output_does_not_depend_on_the_worker_count(tmp_path):
    """`regtool render --workers 2` (forked render processes, one writer thread) writes the same
    bytes as rendering in the loop, and a resumed run the same as one run."""
    import argparse

    from regtool.data import cli

    def render(out, workers, pairs=3):
        parser = argparse.ArgumentParser()
        cli.add_arguments(parser)
        assert cli.run(parser.parse_args(["--out", str(out), "--pairs", str(pairs), "--protocol", "challenging",
                                          "--objects", "2", "--width", "160", "--height", "120",
                                          "--workers", str(workers)])) == 0

    def files(root):
        return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    render(tmp_path / "serial", 1)
    render(tmp_path / "parallel", 2)
    render(tmp_path / "resumed", 2, pairs=1)
    render(tmp_path / "resumed", 2)
    serial = files(tmp_path / "serial")
    assert len([f for f in serial if f.suffix == ".png"]) == 3 * 2 * 5  # rgb, depth, 2 masks, pair mask
    assert files(tmp_path / "parallel") == serial
    assert files(tmp_path / "resumed") == serial


def test_silhouette_from_the_hull_vertices_covers_every_hit():
    """render_scene casts rays only inside the silhouette of the mesh's 3D convex hull vertices
    (MeshAsset.hull_vertex_ids): the projection's convex hull is the hull of the projected hull
    vertices, so every pixel whose ray hits the mesh is cast (the depth equals a ray cast of every
    pixel), and the pixel set differs from the all-vertex one only by rounding at its padded rim."""
    from regtool.data.render import silhouette_pixels

    rng = np.random.default_rng(3)
    for seed in (11, 12, 13):
        asset = procedural_object(seed, detect_symmetry=False)
        assert 4 <= len(asset.hull_vertex_ids) < len(asset.vertices)
        for _ in range(3):
            T = make_transform(random_rotation(rng), [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.5])
            vc = asset.transformed_vertices(T)
            full = set(zip(*silhouette_pixels([vc], K, W, H)))
            hull = set(zip(*silhouette_pixels([vc[asset.hull_vertex_ids]], K, W, H)))
            depth = render_scene([SceneObject(asset, T)], K, W, H).depth_m
            assert len(full) > 100 and len(full ^ hull) <= 0.01 * len(full)
            np.testing.assert_array_equal(depth, render_depth(asset, T, K, W, H))  # every pixel's ray
            assert set(zip(*np.nonzero(depth))) <= hull


def test_nonzero_pixels_matches_numpy_nonzero_order():
    from regtool.data.render import _nonzero_pixels

    rng = np.random.default_rng(0)
    for mask in (rng.uniform(size=(40, 50)) > 0.97, np.zeros((40, 50), bool), np.ones((40, 50), bool)):
        img = mask.astype(np.uint8)
        v, u = _nonzero_pixels(img)
        ev, eu = np.nonzero(img)
        np.testing.assert_array_equal(v, ev)
        np.testing.assert_array_equal(u, eu)
        assert v.dtype == np.int64 and u.dtype == np.int64


def test_shading_matches_the_lambert_blinn_phong_formula():
    """_shade against the formula written out per point: ambient + sum_l I_l max(0, -n.d_l) and
    specular s I_l max(0, n.h / |h|)^shininess with h = -(d_l + view), only where n.d_l < 0."""
    from regtool.data.render import _shade

    rng = np.random.default_rng(4)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    view = rng.normal(size=(200, 3)) + [0, 0, 3]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    albedo = rng.uniform(size=(200, 3)).astype(np.float32)
    light = Lighting(ambient=0.3, directions=np.array([[0.3, 0.5, 1.0], [-1.0, 0.2, 0.5]]),
                     intensities=np.array([0.6, 0.4]), color=np.array([1.0, 0.9, 0.8]), specular=0.2,
                     shininess=12.0)
    out = _shade(albedo, n, view, light)
    for i in range(0, 200, 17):
        total, spec = light.ambient, 0.0
        for d, inten in zip(light.directions, light.intensities):
            d = d / np.linalg.norm(d)
            lam = max(0.0, -n[i] @ d)
            total += inten * lam
            if lam > 0:
                h = -(d + view[i])
                spec += light.specular * inten * max(0.0, n[i] @ h / np.linalg.norm(h)) ** light.shininess
        np.testing.assert_allclose(out[i], albedo[i] * total * light.color + spec, rtol=1e-5, atol=1e-6)


def test_render_cli_jpeg_colour_is_written_by_the_workers_alike(tmp_path):
    """--rgb-format jpg: colour as rgb/*.jpg, the same bytes from forked workers as in the loop."""
    import argparse

    from regtool.data import cli

    def render(out, workers):
        parser = argparse.ArgumentParser()
        cli.add_arguments(parser)
        assert cli.run(parser.parse_args(["--out", str(out), "--pairs", "2", "--protocol", "view-pairs",
                                          "--objects", "2", "--width", "160", "--height", "120",
                                          "--workers", str(workers), "--rgb-format", "jpg"])) == 0
        return {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}

    serial = render(tmp_path / "serial", 1)
    assert len([f for f in serial if f.suffix == ".jpg"]) == 2 * 2
    assert not [f for f in serial if f.suffix == ".png" and f.parts[-2] == "rgb"]
    assert render(tmp_path / "parallel", 2) == serial
