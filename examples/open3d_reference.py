"""Plain Open3D FPFH + RANSAC (+ point-to-plane ICP) next to regtool's fpfh_ransac: a timing and
accuracy reference outside ``regtool bench``.

The plain pipeline is the one of issue 16 (see ``regtool/backends/open3d_reference.py``, which
holds the only copy of it): back-project the masked valid depth, voxel 4% of the reference
cloud's bounding-box diagonal, normals 2 voxels (max_nn 30), FPFH 5 voxels (max_nn 100), RANSAC
on feature matches (mutual filter off, 1.5 voxels, edge-length 0.9 + distance checkers, 100000
iterations, 0.999), then point-to-plane ICP at 1 voxel on the downsampled clouds. It is not
deterministic (Open3D's RANSAC is multi-threaded). The plain timings cover back-projection and
the Open3D calls only; regtool's cover ``regtool.register`` end to end (``res.timings['total']``).

    python examples/open3d_reference.py --data view-pairs --pairs 20
    python examples/open3d_reference.py --data DIR_WRITTEN_BY_regtool_render
    python examples/open3d_reference.py --data real-like --pairs 20

Prints per method: AR ((AR_MSSD + AR_MSPD) / 2, no VSD here), success (MSSD < 0.1 d) and the
median seconds per pair.
"""
from __future__ import annotations

import argparse
from time import perf_counter

import numpy as np

import regtool
from regtool._o3d import o3d
from regtool.backends.open3d_reference import plain_open3d_registration
from regtool.eval import metrics, recalls
from regtool.geometry.se3 import invert_transform
from regtool.preprocess import backproject


def masked_cloud(obs):
    """Observation -> Open3D PointCloud of its masked valid depth (metres, camera frame)."""
    depth_m = obs.depth_m
    points, _ = backproject(depth_m, obs.K, obs.mask & (depth_m > 0))
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="view-pairs", help="protocol name or a `regtool render` directory")
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from regtool.data.pairs import load_pairs

    pairs = load_pairs(args.data, n_pairs=args.pairs, seed=args.seed)
    rows = {name: {"mssd": [], "mspd": [], "seconds": []} for name in
            ("plain Open3D", "plain Open3D + ICP", "regtool fpfh_ransac", "regtool fpfh_ransac + point_to_plane")}
    diam, width, ok = [], [], {name: [] for name in rows}

    def score(name, T_rel, seconds, pair):
        T_est = invert_transform(T_rel) @ pair.T_ref_m2c
        r = rows[name]
        r["mssd"].append(metrics.mssd(T_est, pair.T_query_m2c, pair.model_points, pair.symmetries))
        r["mspd"].append(metrics.mspd(T_est, pair.T_query_m2c, pair.model_points, pair.query.K, pair.symmetries))
        r["seconds"].append(seconds)
        ok[name].append(r["mssd"][-1] < 0.1 * pair.diameter)

    for pair in pairs:
        diam.append(pair.diameter)
        width.append(pair.query.width)
        for icp in (False, True):
            t0 = perf_counter()
            T, *_ = plain_open3d_registration(masked_cloud(pair.query), masked_cloud(pair.ref), icp, args.seed)
            score("plain Open3D + ICP" if icp else "plain Open3D", T, perf_counter() - t0, pair)
        for refine in (None, "point_to_plane"):
            res = regtool.register(pair.query, pair.ref, method="fpfh_ransac", refine=refine, seed=args.seed)
            name = "regtool fpfh_ransac" + (" + point_to_plane" if refine else "")
            score(name, res.transformation, res.timings["total"], pair)

    print(f"{len(pairs)} pairs of {args.data} (seed {args.seed})")
    print("| method | AR (MSSD+MSPD)/2 | success MSSD<0.1d | median s/pair |")
    print("|---|---|---|---|")
    for name, r in rows.items():
        ar = recalls.ar_mssd_mspd(np.array(r["mssd"]), np.array(r["mspd"]), np.array(diam), np.array(width))
        print(f"| {name} | {ar:.3f} | {np.mean(ok[name]):.3f} | {np.median(r['seconds']):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
