"""Real-query pairs: a REAL sensor view of an object as the query, against a reference rendered by
regtool's renderer from the object's mesh at a known relative pose.

The query is the real frame as the camera gave it (its depth, colour, intrinsics and the
object's visible mask). The reference is the object's mesh at a rotation ``angle`` deg away from
the query's (random axis, ``ANGLE_RANGE_DEG``), placed elsewhere in a rendered image of its own (a
random camera, table plane and lighting; ``regtool.data.scene``) and observed through the default
sensor model (reference sensor noise on). This is the single-reference setting with a real query:
what real depth does (holes, edge artefacts, mask-to-depth misalignment) is on the query side only.

Ground truth (metres, model -> camera): T_query_m2c is the frame's pose of the object; T_ref_m2c is
the pose the reference was rendered at, so T_ref_from_query = T_ref_m2c @ inv(T_query_m2c). Pair k
of an object is a pure function of (seed, the object's name, k).

Folder layout (``scene.json`` beside ``rgb.png`` and ``depth.png``; see data_samples/real/README.md in the repository):
per object ``name``, ``T_model_to_camera`` (4, 4) metres, and either ``mask`` (a 0/255 PNG path
relative to the folder) or ``label_id`` (a value of ``label.png``); the mesh is ``mesh`` (a path) or
``models/NAME.ply`` when that file exists; model points ``model_points`` or ``models/NAME.xyz``.
Objects without a mesh are left out (they cannot be rendered).
"""
from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regtool.errors import InputError

REAL_QUERY_PROTOCOL = "real-query"
ANGLE_RANGE_DEG = (10.0, 85.0)
ROTATIONS_PER_OBJECT = 12
MIN_MASK_DEPTH_PIXELS = 50


@dataclass
class RealObject:
    """One object of a real frame: name, T_m2c (4, 4) metres, mask (H, W) bool visible pixels,
    mesh path, model_points (M, 3) metres model frame, diameter (m)."""

    name: str
    T_m2c: np.ndarray
    mask: np.ndarray
    mesh_path: str | None
    model_points: np.ndarray
    diameter: float


def _read_image(path: Path, flags: int):
    import cv2

    image = cv2.imread(str(path), flags)
    if image is None:
        raise InputError(f"real: could not read {path}")
    return image


def load_real_scene(folder) -> dict:
    """A real frame folder -> {rgb (H, W, 3) uint8 RGB, depth (H, W) uint16, K (3, 3), depth_scale
    (m per unit), objects: [RealObject]} (objects with a mesh and at least
    MIN_MASK_DEPTH_PIXELS valid depth pixels inside their mask)."""
    import cv2
    from scipy.spatial.distance import pdist

    from regtool.geometry.se3 import project_to_rotation

    folder = Path(folder)
    if not (folder / "scene.json").is_file():
        raise InputError(f"real: {folder} has no scene.json (expected rgb.png, depth.png, scene.json, models/)")
    scene = json.loads((folder / "scene.json").read_text())
    rgb = cv2.cvtColor(_read_image(folder / "rgb.png", cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = _read_image(folder / "depth.png", cv2.IMREAD_UNCHANGED)
    label = None
    objects = []
    for entry in scene.get("objects", []):
        name = str(entry["name"])
        mesh = folder / entry["mesh"] if entry.get("mesh") else folder / "models" / f"{name}.ply"
        if not mesh.is_file():
            continue
        if entry.get("mask"):
            mask = _read_image(folder / entry["mask"], cv2.IMREAD_GRAYSCALE) > 127
        elif "label_id" in entry:
            if label is None:
                label = _read_image(folder / "label.png", cv2.IMREAD_UNCHANGED)
            mask = label == int(entry["label_id"])
        else:
            raise InputError(f"real: object {name} in {folder / 'scene.json'} has neither 'mask' nor 'label_id'")
        if mask.shape != depth.shape:
            raise InputError(f"real: the mask of {name} is {mask.shape}, the depth {depth.shape}")
        if int(((depth > 0) & mask).sum()) < MIN_MASK_DEPTH_PIXELS:
            continue
        points_file = folder / entry["model_points"] if entry.get("model_points") else folder / "models" / f"{name}.xyz"
        if points_file.is_file():
            points = np.loadtxt(points_file)[:, :3]
        else:
            from regtool.data.mesh_sources import load_mesh

            points = load_mesh(mesh, units="m").model_points(2000)
        diameter = float(entry.get("diameter_m") or pdist(points[:: max(1, len(points) // 1000)]).max())
        T, _ = project_to_rotation(np.asarray(entry["T_model_to_camera"], dtype=np.float64))
        objects.append(RealObject(name, T, mask, str(mesh), points, diameter))
    return {"rgb": rgb, "depth": depth, "K": np.asarray(scene["K"], dtype=np.float64),
            "depth_scale": float(scene["depth_scale"]), "objects": objects}


def has_meshes(folder) -> bool:
    """True when the real frame folder's scene.json names an object with a mesh file."""
    folder = Path(folder)
    try:
        scene = json.loads((folder / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    return any((folder / o["mesh"] if o.get("mesh") else folder / "models" / f"{o['name']}.ply").is_file()
               for o in scene.get("objects", []))


def real_query_pairs(folder, n_pairs: int | None = None, seed: int = 0,
                     rotations_per_object: int = ROTATIONS_PER_OBJECT) -> list:
    """Real-query Pairs of the frame in ``folder``: ``rotations_per_object`` per object with a
    mesh, objects in turn (pair k is object k % n, its (k // n)-th rotation), the first
    ``n_pairs`` of them (default: all). Pair ids: real-query_SEED_FOLDER_NAME_J. See the module docstring."""
    from regtool.data.mesh_sources import load_mesh
    from regtool.data.pair_types import Pair
    from regtool.data.views import observe, render_target_view
    from regtool.data.scene import SceneConfig
    from regtool.data.sensor import SensorConfig
    from regtool.geometry.se3 import random_rotation, rotation_angle_deg
    from regtool.observation import Observation

    frame = load_real_scene(folder)
    objects = frame["objects"]
    if not objects:
        raise InputError(f"real: no object of {folder} has a mesh and depth inside its mask")
    assets = [load_mesh(o.mesh_path, units="m", obj_id=o.name) for o in objects]
    total = len(objects) * int(rotations_per_object)
    n = total if n_pairs is None else min(int(n_pairs), total)
    scene_cfg = SceneConfig(n_distractors=(0, 0))
    pairs = []
    for k in range(n):
        i, j = k % len(objects), k // len(objects)
        obj, asset = objects[i], assets[i]
        rng = np.random.default_rng([int(seed), 17, zlib.crc32(obj.name.encode()), j])
        delta = random_rotation(rng, max_angle_deg=ANGLE_RANGE_DEG[1], min_angle_deg=ANGLE_RANGE_DEG[0])
        R_ref = delta @ obj.T_m2c[:3, :3]
        r_view = render_target_view(asset, R_ref, rng, [], scene_cfg)
        ref = observe(r_view, rng, SensorConfig(), r_view.mask_visib)
        query = Observation(rgb=frame["rgb"], depth=frame["depth"], K=frame["K"], mask=obj.mask,
                            depth_scale=frame["depth_scale"])
        pairs.append(Pair(pair_id=f"{REAL_QUERY_PROTOCOL}_{seed}_{Path(folder).name}_{obj.name}_{j:03d}", query=query, ref=ref,
                          T_query_m2c=obj.T_m2c.copy(), T_ref_m2c=r_view.T_m2c.copy(), obj_id=obj.name,
                          model_points=obj.model_points, diameter=obj.diameter, symmetries=np.eye(4)[None],
                          mesh_path=obj.mesh_path, protocol=REAL_QUERY_PROTOCOL,
                          rotation_deg=rotation_angle_deg(delta), query_visib_mask=obj.mask.copy(),
                          meta={"frame": Path(folder).name, "ref_visib_fract": r_view.visib_fract}))
    return pairs
