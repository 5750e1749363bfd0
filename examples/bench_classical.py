"""Time each classical regtool backend per pair, and regtool's fpfh_ransac against the same
Open3D pipeline called directly on the same clouds (voxel grid, normals towards the camera, FPFH,
``registration_ransac_based_on_feature_matching`` with mutual filter, edge-length + distance
checkers, 100000 iterations / 0.999 confidence).

Pairs: the real YCB-V frame's objects (query = the object's back-projected points, reference =
the same points moved by a known random motion plus 1 mm noise) and a synthetic non-symmetric
shape. Timings are medians over ``--repeats`` interleaved runs (the machine may be shared).

    python examples/bench_classical.py [--real data_samples/real/ycbv_000001] [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from time import perf_counter

import numpy as np

import regtool
from regtool._o3d import o3d
from regtool.geometry.se3 import make_transform, random_rotation, rotation_error_deg, transform_points
from regtool.preprocess import view_from_point_cloud

BACKENDS = ("fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp", "icp")
VOXEL_REL, NORMAL_MULT, FEATURE_MULT, DIST_MULT = 0.04, 2.0, 5.0, 1.5   # regtool's fpfh defaults


def open3d_fpfh_ransac(query_pcd, ref_pcd, seed: int = 0) -> np.ndarray:
    """The plain Open3D pipeline with regtool's default scales (voxel from the reference extent)."""
    reg = o3d.pipelines.registration
    extent = view_from_point_cloud(ref_pcd, "ref").extent
    voxel = VOXEL_REL * extent
    feats = []
    for pcd in (query_pcd, ref_pcd):
        down = pcd.voxel_down_sample(voxel)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_MULT * voxel, max_nn=30))
        down.orient_normals_towards_camera_location(np.zeros(3))
        fpfh = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=FEATURE_MULT * voxel, max_nn=100))
        feats.append((down, fpfh))
    (q, fq), (r, fr) = feats
    dist = DIST_MULT * voxel
    o3d.utility.random.seed(seed)
    result = reg.registration_ransac_based_on_feature_matching(
        q, r, fq, fr, True, dist, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(result.transformation)


def real_pairs(real_dir: Path, rng) -> list[tuple[str, object, object, np.ndarray]]:
    """(name, query PointCloud, ref PointCloud, T_ref_from_query) per object of the real frame."""
    import cv2

    scene = json.loads((real_dir / "scene.json").read_text())
    rgb = cv2.cvtColor(cv2.imread(str(real_dir / "rgb.png")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(real_dir / "depth.png"), cv2.IMREAD_UNCHANGED)
    label = cv2.imread(str(real_dir / "label.png"), cv2.IMREAD_UNCHANGED)
    pairs = []
    for obj in scene["objects"]:
        obs = regtool.Observation(rgb=rgb, depth=depth, K=scene["K"], mask=label == obj["label_id"],
                                  depth_scale=scene["depth_scale"])
        from regtool.preprocess import prepare_view

        view = prepare_view(obs, name="query")
        # the object turns about its own centre (by up to 60 deg) and shifts: still facing the camera
        R, centre = random_rotation(rng, 60.0), view.centre
        T = make_transform(R, centre - R @ centre + rng.normal(scale=0.02, size=3))
        ref_pts = transform_points(T, view.points) + rng.normal(scale=0.001, size=view.points.shape)
        q = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(view.points))
        r = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref_pts))
        pairs.append((f"real:{obj['name']} ({len(view.points)} pts)", q, r, T))
    return pairs


def synthetic_pairs(rng, n: int = 3):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests._classical_shapes import asymmetric_mesh, moved_pair

    mesh = asymmetric_mesh()
    pairs = []
    for i in range(n):
        T = make_transform(random_rotation(rng, 90.0), rng.normal(scale=0.03, size=3))
        q, r = moved_pair(mesh, T, rng, n=3000)
        # no given normals: both pipelines estimate them towards the camera
        q.normals = o3d.utility.Vector3dVector(np.zeros((0, 3)))
        r.normals = o3d.utility.Vector3dVector(np.zeros((0, 3)))
        pairs.append((f"synthetic:{i} (3150 pts)", q, r, T))
    return pairs


def centroid_error(T_est, T_gt, query_pcd) -> float:
    """Distance (m) between where T_est and T_gt put the query cloud's centroid."""
    c = np.asarray(query_pcd.points).mean(axis=0, keepdims=True)
    return float(np.linalg.norm(transform_points(T_est, c) - transform_points(T_gt, c)))


def median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = perf_counter()
        out = fn()
        times.append(perf_counter() - t0)
    return float(np.median(times)), out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[1] / "data_samples" / "real" / "ycbv_000001",
                        help="a real frame folder (default: the repository's YCB-Video frame)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    pairs = (real_pairs(args.real, rng) if (args.real / "scene.json").exists() else []) + synthetic_pairs(rng)

    for name, q, r, T in pairs[:1]:   # warm-up: imports, Open3D thread pool
        regtool.register(q, r, method="fpfh_ransac")
        open3d_fpfh_ransac(q, r)

    print(f"{'pair':40s} {'method':24s} {'time ms':>8s} {'rot deg':>8s} {'ctr mm':>8s}   "
          "(ctr: error at the query centroid)")
    ratios = []
    for name, q, r, T in pairs:
        # regtool's fpfh_ransac and the direct Open3D pipeline alternate, so load changes hit both
        t_o3d, t_reg, t_est = [], [], []
        for _ in range(args.repeats):
            t0 = perf_counter()
            T_o3d = open3d_fpfh_ransac(q, r, args.seed)
            t1 = perf_counter()
            res = regtool.register(q, r, method="fpfh_ransac", seed=args.seed)
            t_o3d.append(t1 - t0)
            t_reg.append(perf_counter() - t1)
            t_est.append(res.timings["estimate"])
        rows = [("open3d fpfh+ransac", float(np.median(t_o3d)), T_o3d),
                ("fpfh_ransac", float(np.median(t_reg)), res.transformation),
                ("  (fpfh_ransac estimate)", float(np.median(t_est)), res.transformation)]
        ratios.append(rows[1][1] / rows[0][1])
        for method in BACKENDS[1:]:
            t, out = median_time(lambda: regtool.register(q, r, method=method, seed=args.seed), args.repeats)
            rows.append((method, t, out.transformation))
        for method, t, T_est in rows:
            print(f"{name:40s} {method:24s} {1e3 * t:8.1f} {rotation_error_deg(T_est, T):8.2f} "
                  f"{1e3 * centroid_error(T_est, T, q):8.2f}")
    print(f"regtool fpfh_ransac register() total / direct Open3D pipeline: median {np.median(ratios):.3f}, "
          f"per pair {[round(x, 3) for x in ratios]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
