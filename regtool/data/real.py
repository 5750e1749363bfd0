"""Real-depth pairs from one real RGB-D frame with ground truth (a BOP-like ``scene.json`` folder).

A real frame holds one view per object, so a pair is that real view against itself under a known
rigid motion: the reference is the object's real back-projected points (real noise, real edges,
real holes) moved by a random rotation about the object's centre (and a small translation) and
z-buffered into the same camera; the query is the real view with part of its mask cut away by a
simulated occluder (a random half-plane covering 10-40% of it). Nothing about the pose is learnt
from the motion: both views keep the frame's sensor artefacts, the reference sees the same
surface from another viewpoint.

Ground truth (metres, model -> camera): T_query_m2c = the frame's pose; T_ref_m2c =
T_motion @ T_query_m2c, so T_ref_from_query = T_motion. Model points come from
``models/NAME.xyz``; no symmetries are assumed (stricter) and there is no mesh (AR without VSD).

Folder layout (``data_samples/real/ycbv_000001`` of the repository is one): rgb.png (BGR as OpenCV writes it),
depth.png (uint16), label.png (uint8 label ids), scene.json (K, depth_scale metres per unit,
objects: name, label_id, T_model_to_camera), models/NAME.xyz.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from regtool.errors import InputError

REAL_PROTOCOL = "real-frame"
ANGLE_RANGE_DEG = (5.0, 60.0)
OCCLUDED_FRACTION = (0.1, 0.4)
MAX_TRANSLATION_M = 0.02


def load_real_frame(folder) -> dict:
    """The frame as a dict: rgb (H, W, 3) uint8 RGB, depth (H, W) uint16, label (H, W), K (3, 3),
    depth_scale (m per unit), objects [{name, label_id, T_model_to_camera (4, 4)}],
    model_points {name: (M, 3) metres}."""
    import cv2

    folder = Path(folder)
    if not (folder / "scene.json").exists():
        raise InputError(f"real: {folder} has no scene.json (expected rgb.png, depth.png, label.png, "
                         "scene.json, models/)")
    scene = json.loads((folder / "scene.json").read_text())
    bgr = cv2.imread(str(folder / "rgb.png"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    label = cv2.imread(str(folder / "label.png"), cv2.IMREAD_UNCHANGED)
    if bgr is None or depth is None or label is None:
        raise InputError(f"real: could not read rgb.png, depth.png and label.png in {folder}")
    from regtool.geometry.se3 import project_to_rotation

    objects = []
    for o in scene["objects"]:
        T, _ = project_to_rotation(np.asarray(o["T_model_to_camera"], dtype=np.float64))
        objects.append({"name": o["name"], "label_id": int(o["label_id"]), "T_model_to_camera": T})
    models = {o["name"]: np.loadtxt(folder / "models" / f"{o['name']}.xyz")[:, :3] for o in objects}
    return {"rgb": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "depth": depth, "label": label,
            "K": np.asarray(scene["K"], dtype=np.float64), "depth_scale": float(scene["depth_scale"]),
            "objects": objects, "model_points": models}


def zbuffer_view(points: np.ndarray, colors: np.ndarray, K: np.ndarray, shape: tuple[int, int]):
    """Camera-frame points (N, 3) m with colours (N, 3) uint8 -> (depth (H, W) float32 m, rgb
    (H, W, 3) uint8, mask (H, W) bool): each point splats onto the 2 x 2 pixels around its
    projection, the nearest point wins."""
    H, W = shape
    z = points[:, 2]
    front = z > 1e-6
    points, colors, z = points[front], colors[front], z[front]
    u = points[:, 0] / z * K[0, 0] + K[0, 2]
    v = points[:, 1] / z * K[1, 1] + K[1, 2]
    depth = np.full(H * W, np.inf)
    owner = np.full(H * W, -1, dtype=np.int64)
    u0, v0 = np.floor(u - 0.5).astype(int), np.floor(v - 0.5).astype(int)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            idx = vv[ok] * W + uu[ok]
            np.minimum.at(depth, idx, z[ok])
    for du in (0, 1):      # the nearest point's colour
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            idx = vv[ok] * W + uu[ok]
            win = z[ok] <= depth[idx]
            owner[idx[win]] = np.nonzero(ok)[0][win]
    mask = np.isfinite(depth)
    rgb = np.zeros((H * W, 3), np.uint8)
    rgb[mask] = colors[owner[mask]]
    depth[~mask] = 0
    return depth.reshape(H, W).astype(np.float32), rgb.reshape(H, W, 3), mask.reshape(H, W)


def occlude_half_plane(mask: np.ndarray, rng: np.random.Generator, fraction: tuple[float, float]) -> np.ndarray:
    """Remove a random half-plane (random direction) covering a fraction ~ U(fraction) of the mask."""
    v, u = np.nonzero(mask)
    angle = rng.uniform(0, 2 * np.pi)
    proj = u * np.cos(angle) + v * np.sin(angle)
    cut = np.quantile(proj, 1.0 - rng.uniform(*fraction))
    out = mask.copy()
    out[v[proj > cut], u[proj > cut]] = False
    return out


def real_frame_pairs(folder, n_pairs: int = 12, seed: int = 0) -> list:
    """``n_pairs`` real-depth Pairs (objects taken in turn) from the frame in ``folder``; pair k is
    a pure function of (seed, k). See the module docstring."""
    from regtool.data.pair_types import Pair
    from regtool.geometry.camera import backproject
    from regtool.geometry.se3 import make_transform, random_rotation, rotation_angle_deg
    from regtool.observation import Observation
    from scipy.spatial.distance import pdist

    frame = load_real_frame(folder)
    K, H, W = frame["K"], frame["depth"].shape[0], frame["depth"].shape[1]
    depth_m = frame["depth"].astype(np.float64) * frame["depth_scale"]
    pairs = []
    for k in range(int(n_pairs)):
        obj = frame["objects"][k % len(frame["objects"])]
        rng = np.random.default_rng([int(seed), 7, k])
        mask = frame["label"] == obj["label_id"]
        points, pixels = backproject(depth_m, K, mask & (depth_m > 0))
        if len(points) < 50:
            raise InputError(f"real: object {obj['name']} has only {len(points)} depth pixels")
        colors = frame["rgb"][pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
        centre = np.median(points, axis=0)
        R = random_rotation(rng, ANGLE_RANGE_DEG[1], ANGLE_RANGE_DEG[0])
        t_extra = rng.uniform(-MAX_TRANSLATION_M, MAX_TRANSLATION_M, size=3)
        T_motion = make_transform(R, centre - R @ centre + t_extra)      # turn about the centre
        moved = points @ R.T + T_motion[:3, 3]
        ref_depth, ref_rgb, ref_mask = zbuffer_view(moved, colors, K, (H, W))
        query_mask = occlude_half_plane(mask, rng, OCCLUDED_FRACTION)
        query = Observation(rgb=frame["rgb"], depth=frame["depth"], K=K, mask=query_mask,
                            depth_scale=frame["depth_scale"])
        ref = Observation(rgb=ref_rgb, depth=ref_depth, K=K, mask=ref_mask, depth_scale=1.0)
        T_q = obj["T_model_to_camera"]
        model = frame["model_points"][obj["name"]]
        lo, hi = model.min(axis=0), model.max(axis=0)
        diameter = float(pdist(model[:: max(1, len(model) // 1000)]).max())
        pairs.append(Pair(pair_id=f"{REAL_PROTOCOL}_{seed}_{k:06d}", query=query, ref=ref, T_query_m2c=T_q.copy(),
                          T_ref_m2c=T_motion @ T_q, obj_id=obj["name"], model_points=model, diameter=diameter,
                          symmetries=np.eye(4)[None], mesh_path=None, protocol=REAL_PROTOCOL,
                          rotation_deg=rotation_angle_deg(R), query_visib_mask=query_mask.copy(),
                          meta={"occluded_fraction": 1.0 - query_mask.sum() / mask.sum(),
                                "bbox_m": (hi - lo).tolist()}))
    return pairs
