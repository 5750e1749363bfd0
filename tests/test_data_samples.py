"""The bundled data_samples/: they load, and their ground truth agrees with their depth images."""
from pathlib import Path

import numpy as np
import pytest

from regtool._o3d import o3d
from regtool.data import load_pairs
from regtool.geometry import transform_points
from regtool.preprocess import backproject

SAMPLES = Path(__file__).resolve().parents[1] / "data_samples"


@pytest.fixture(scope="module")
def pairs():
    return load_pairs(SAMPLES)


def test_samples_hold_view_pairs_and_challenging_pairs(pairs):
    protocols = {p.protocol for p in pairs}
    assert {"view-pairs", "challenging"} <= protocols and len(pairs) >= 4
    for p in pairs:
        if p.protocol == "challenging":
            assert 60 <= p.rotation_deg <= 90 and p.query.mask.sum() > p.query_visib_mask.sum()


def test_sample_depth_agrees_with_ground_truth_poses_and_meshes(pairs):
    for p in pairs:
        mesh = o3d.io.read_triangle_mesh(p.mesh_path)
        scene = o3d.t.geometry.RaycastingScene()
        verts_ref = transform_points(p.T_ref_m2c, np.asarray(mesh.vertices))
        scene.add_triangles(o3d.core.Tensor(verts_ref.astype(np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.triangles).astype(np.uint32)))
        pts_q, _ = backproject(p.query.depth_m, p.query.K, p.query_visib_mask & (p.query.depth_m > 0))
        dist = scene.compute_distance(o3d.core.Tensor(transform_points(p.T_ref_from_query, pts_q).astype(np.float32))).numpy()
        # sensor noise (Kinect-like, mm) and flying pixels: the median point sits on the surface
        assert np.median(dist) < 0.004 and np.mean(dist < 0.01) > 0.9
