import json

import cv2
import numpy as np
import pytest

from tests._real_data import real_data


@pytest.fixture(scope="session")
def real_frame():
    """The real YCB-V frame: dict with rgb (RGB uint8), depth (uint16), label, K, depth_scale,
    objects (name, label_id, T_model_to_camera), model_points {name: (M, 3) metres}."""
    d = real_data("ycbv_000001")
    scene = json.loads((d / "scene.json").read_text())
    rgb = cv2.cvtColor(cv2.imread(str(d / "rgb.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(d / "depth.png"), cv2.IMREAD_UNCHANGED)
    label = cv2.imread(str(d / "label.png"), cv2.IMREAD_UNCHANGED)
    models = {o["name"]: np.loadtxt(d / "models" / f"{o['name']}.xyz")[:, :3] for o in scene["objects"]}
    return {"dir": d, "rgb": rgb, "depth": depth, "label": label, "K": np.array(scene["K"]),
            "depth_scale": scene["depth_scale"], "objects": scene["objects"], "model_points": models}


def make_box_depth(T_m2c=None, size=(0.08, 0.05, 0.03), K=None, shape=(240, 320), z_plane=0.9):
    """Analytic depth image of a box (model frame centred) in front of a plane: (depth_m, mask, K).
    Rendered by ray casting with Open3D so tests have a tiny scene without the data module."""
    from regtool._o3d import o3d

    if K is None:
        K = np.array([[300.0, 0, shape[1] / 2], [0, 300.0, shape[0] / 2], [0, 0, 1]])
    if T_m2c is None:
        T_m2c = np.eye(4)
        T_m2c[2, 3] = 0.6
    box = o3d.geometry.TriangleMesh.create_box(*size)
    box.translate(-np.asarray(size) / 2)
    box.transform(T_m2c)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)), shape[1], shape[0])
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy()
    # create_rays_pinhole gives unit-norm directions: convert ray length to z depth
    dirs = rays.numpy()[..., 3:]
    depth = t * dirs[..., 2]
    mask = np.isfinite(depth)
    depth = np.where(mask, depth, z_plane)
    return depth, mask, K
