"""BOP format reader (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md);
the writer is ``regtool.data.bop_writer``.

Units at this boundary, converted once: BOP files hold poses, model vertices, diameters, extents
and symmetry offsets in MILLIMETRES and ``depth_scale`` in MILLIMETRES PER DEPTH UNIT (per image
in scene_camera.json: 1.0 for most, 0.1 for YCB-V). Inside regtool everything is metres and
Observation.depth_scale is METRES per unit.

Layout:
  ROOT/models/obj_XXXXXX.ply (mm), models/models_info.json, [models_m/obj_XXXXXX.ply (metres, regtool)]
  ROOT/camera.json, ROOT/test_targets_bop19.json
  ROOT/SPLIT/SCENE(06d)/{rgb,depth,mask,mask_visib}/, scene_camera.json, scene_gt.json, scene_gt_info.json
  ROOT/pairs.json (regtool pair list: query/reference image and object ids)
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from regtool.data.asset import MeshAsset
from regtool.errors import InputError

PAIRS_FORMAT = "regtool-pairs-1"


# ------------------------------------------------------------------------- json io
def read_json(path: str | os.PathLike, what: str = "file"):
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what}: {path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{what}: {path} is not valid JSON ({exc})") from exc


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _key(d: dict, key: str, path, where: str = ""):
    if not isinstance(d, dict) or key not in d:
        raise InputError(f"{path}: missing key '{key}'{(' in ' + where) if where else ''}")
    return d[key]


def _floats(value, n: int, path, key: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: key '{key}' in {where} must be {n} numbers") from exc
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: key '{key}' in {where} must be {n} finite numbers, got {arr.size}")
    return arr


def pose_from_bop_with_deviation(R, t, path="pose", where="") -> tuple[np.ndarray, float]:
    """cam_R_m2c (9, row-major), cam_t_m2c (3, mm) -> ((4, 4) metres, deviation). Rotations in
    files are rounded (LM-O's deviate by up to 2e-3 from orthonormal), so R is projected to the
    nearest rotation (SVD) here, once; deviation = max |R R^T - I| of the file's R."""
    from regtool.geometry.se3 import project_to_rotation

    T = np.eye(4)
    T[:3, :3] = _floats(R, 9, path, "cam_R_m2c", where).reshape(3, 3)
    T[:3, 3] = _floats(t, 3, path, "cam_t_m2c", where) * 1e-3
    if np.linalg.det(T[:3, :3]) <= 0:
        raise InputError(f"{path}: cam_R_m2c in {where} is not a rotation (determinant <= 0)")
    return project_to_rotation(T)


def pose_from_bop(R, t, path="pose", where="") -> np.ndarray:
    """cam_R_m2c (9, row-major), cam_t_m2c (3, mm) -> (4, 4) metres, R projected to the nearest
    rotation (``pose_from_bop_with_deviation``)."""
    return pose_from_bop_with_deviation(R, t, path, where)[0]


def pose_to_bop(T: np.ndarray) -> dict:
    return {"cam_R_m2c": np.asarray(T)[:3, :3].reshape(-1).tolist(),
            "cam_t_m2c": (np.asarray(T)[:3, 3] * 1e3).tolist()}


# ----------------------------------------------------------------------- reading
def read_models_info(root: str | os.PathLike) -> dict[int, dict]:
    """models/models_info.json -> {obj_id: {"diameter" m, "extents" (3,) m, "min" (3,) m,
    "symmetries_discrete" [(4, 4) m], "symmetries_continuous" [{"axis", "offset" m}]}}."""
    path = Path(root) / "models" / "models_info.json"
    data = read_json(path, "models_info")
    out = {}
    for k, info in data.items():
        where = f"object {k}"
        try:
            obj_id = int(k)
        except ValueError as exc:
            raise InputError(f"{path}: object keys must be integer ids, got {k!r}") from exc
        diam = float(_key(info, "diameter", path, where)) * 1e-3
        ext = np.array([info.get("size_x", 0), info.get("size_y", 0), info.get("size_z", 0)], float) * 1e-3
        mins = np.array([info.get("min_x", 0), info.get("min_y", 0), info.get("min_z", 0)], float) * 1e-3
        disc = []
        for s in info.get("symmetries_discrete", []):
            S = _floats(s, 16, path, "symmetries_discrete", where).reshape(4, 4)
            S[:3, 3] *= 1e-3
            disc.append(S)
        cont = []
        for c in info.get("symmetries_continuous", []):
            axis = _floats(_key(c, "axis", path, where + " symmetries_continuous"), 3, path, "axis", where)
            offset = _floats(c.get("offset", [0, 0, 0]), 3, path, "offset", where) * 1e-3
            cont.append({"axis": axis.tolist(), "offset": offset.tolist()})
        out[obj_id] = {"diameter": diam, "extents": ext, "min": mins,
                       "symmetries_discrete": disc, "symmetries_continuous": cont}
    return out


def read_scene_camera(scene_dir: str | os.PathLike) -> dict[int, dict]:
    """scene_camera.json -> {im_id: {"K": (3, 3), "depth_scale_m": metres per depth unit}}."""
    path = Path(scene_dir) / "scene_camera.json"
    data = read_json(path, "scene_camera")
    out = {}
    for k, cam in data.items():
        where = f"image {k}"
        K = _floats(_key(cam, "cam_K", path, where), 9, path, "cam_K", where).reshape(3, 3)
        out[int(k)] = {"K": K, "depth_scale_m": float(cam.get("depth_scale", 1.0)) * 1e-3}
    return out


def read_scene_gt(scene_dir: str | os.PathLike) -> dict[int, list[dict]]:
    """scene_gt.json -> {im_id: [{"obj_id": int, "T_m2c": (4, 4) metres, "R_deviation": float}, ...]}
    (R projected to the nearest rotation; R_deviation = max |R R^T - I| as the file had it)."""
    path = Path(scene_dir) / "scene_gt.json"
    data = read_json(path, "scene_gt")
    out = {}
    for k, gts in data.items():
        lst = []
        for i, gt in enumerate(gts):
            where = f"image {k}, annotation {i}"
            T, dev = pose_from_bop_with_deviation(_key(gt, "cam_R_m2c", path, where),
                                                  _key(gt, "cam_t_m2c", path, where), path, where)
            lst.append({"obj_id": int(_key(gt, "obj_id", path, where)), "T_m2c": T, "R_deviation": dev})
        out[int(k)] = lst
    return out


def read_scene_gt_info(scene_dir: str | os.PathLike) -> dict[int, list[dict]]:
    """scene_gt_info.json -> {im_id: [{"visib_fract", "px_count_visib", "bbox_visib", ...}]} (or {})."""
    path = Path(scene_dir) / "scene_gt_info.json"
    if not path.exists():
        return {}
    return {int(k): v for k, v in read_json(path, "scene_gt_info").items()}


def read_test_targets(root: str | os.PathLike, name: str = "test_targets_bop19.json") -> list[dict]:
    path = Path(root) / name
    data = read_json(path, "test_targets")
    for i, t in enumerate(data):
        for key in ("scene_id", "im_id", "obj_id"):
            _key(t, key, path, f"entry {i}")
    return data


def _image_file(scene_dir: Path, folder: str, name: str) -> Path:
    for ext in (".png", ".jpg", ".tif"):
        p = scene_dir / folder / (name + ext)
        if p.exists():
            return p
    raise InputError(f"{folder}: no image {scene_dir / folder / name}.png/.jpg")


def _read_image(path: Path, flags) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(f"{path}: could not be read as an image")
    return img


@lru_cache(maxsize=32)
def _scene_cache(scene_dir: str):
    return read_scene_camera(scene_dir), read_scene_gt(scene_dir), read_scene_gt_info(scene_dir)


def load_instance(root, split: str, scene_id: int, im_id: int, gt_id: int, mask_path=None):
    """One annotated object instance -> (Observation with its mask, T_m2c (4, 4) metres, obj_id,
    mask_visib (H, W) bool). The Observation's mask is ``mask_path`` if given, else mask_visib."""
    from regtool.observation import Observation

    scene_dir = Path(root) / split / f"{int(scene_id):06d}"
    cams, gts, _ = _scene_cache(str(scene_dir))
    if im_id not in cams:
        raise InputError(f"{scene_dir / 'scene_camera.json'}: no entry for image {im_id}")
    if im_id not in gts or gt_id >= len(gts[im_id]):
        raise InputError(f"{scene_dir / 'scene_gt.json'}: no annotation {gt_id} for image {im_id}")
    name = f"{im_id:06d}"
    rgb_path = _image_file(scene_dir, "rgb", name)
    rgb = cv2.cvtColor(_read_image(rgb_path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = _read_image(_image_file(scene_dir, "depth", name), cv2.IMREAD_ANYDEPTH)
    visib = _read_image(_image_file(scene_dir, "mask_visib", f"{name}_{gt_id:06d}"), cv2.IMREAD_GRAYSCALE) > 0
    mask = visib if mask_path is None else _read_image(Path(root) / mask_path, cv2.IMREAD_GRAYSCALE) > 0
    obs = Observation(rgb=rgb, depth=depth, K=cams[im_id]["K"], mask=mask,
                      depth_scale=cams[im_id]["depth_scale_m"])
    gt = gts[im_id][gt_id]
    return obs, gt["T_m2c"], gt["obj_id"], visib


@lru_cache(maxsize=64)
def load_model(root: str, obj_id: int) -> MeshAsset:
    """models/obj_XXXXXX.ply (mm) -> MeshAsset in metres with models_info symmetries."""
    from regtool._o3d import o3d

    path = Path(root) / "models" / f"obj_{int(obj_id):06d}.ply"
    if not path.exists():
        raise InputError(f"model: {path} does not exist")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"model: {path} has no triangles")
    info = read_models_info(root).get(int(obj_id))
    if info is None:
        raise InputError(f"{Path(root) / 'models' / 'models_info.json'}: no entry for object {obj_id}")
    verts = np.asarray(mesh.vertices) * 1e-3
    kw = {}
    if mesh.has_vertex_colors():
        kw = {"mode": "vertex", "vertex_colors": np.asarray(mesh.vertex_colors, np.float32)}
    name = f"{Path(root).resolve().name}_obj_{int(obj_id):06d}"
    return MeshAsset(obj_id=name, vertices=verts, triangles=np.asarray(mesh.triangles), source=str(path),
                     symmetries_discrete=info["symmetries_discrete"],
                     symmetries_continuous=info["symmetries_continuous"], meta={"bop_obj_id": int(obj_id)}, **kw)


# ----------------------------------------------------------------------- writing
def read_pair_list(path: str | os.PathLike) -> dict:
    """Validate a pair-list JSON: {"split", "pairs": [{"pair_id", "obj_id", "query": {"scene_id",
    "im_id", "gt_id"}, "ref": {...}, "protocol"?, "rotation_deg"?, "query_mask"?, "ref_mask"?}]}."""
    path = Path(path)
    data = read_json(path, "pairs")
    pairs = _key(data, "pairs", path)
    if not isinstance(pairs, list):
        raise InputError(f"{path}: key 'pairs' must be a list")
    for i, p in enumerate(pairs):
        where = f"pair {i}"
        _key(p, "obj_id", path, where)
        for side in ("query", "ref"):
            view = _key(p, side, path, where)
            for k in ("scene_id", "im_id"):
                _key(view, k, path, f"{where} {side}")
    return data


def _gt_deviation(root: Path, split: str, *views) -> float:
    """The largest R_deviation of the ground truth of the given pair views ({scene_id, im_id, gt_id})."""
    devs = []
    for v in views:
        _, gts, _ = _scene_cache(str(Path(root) / split / f"{int(v['scene_id']):06d}"))
        devs.append(gts[int(v["im_id"])][int(v.get("gt_id", 0))].get("R_deviation", 0.0))
    return float(max(devs))


def read_pair_set(root: str | os.PathLike, n_pairs: int | None = None, pair_list: str | os.PathLike | None = None,
                  split: str | None = None):
    """Pairs of a BOP dataset from its pair list (default ROOT/pairs.json) -> list[Pair]."""
    from regtool.data.pair_types import Pair
    from regtool.data.symmetry import symmetry_reduced_angle_deg, symmetry_transforms

    root = Path(root)
    data = read_pair_list(pair_list or root / "pairs.json")
    split = split or data.get("split", "test")
    entries = data["pairs"][: None if n_pairs is None else int(n_pairs)]
    out = []
    for i, p in enumerate(entries):
        q, r = p["query"], p["ref"]
        query, Tq, obj_q, visib_q = load_instance(root, split, int(q["scene_id"]), int(q["im_id"]),
                                                  int(q.get("gt_id", 0)), p.get("query_mask"))
        ref, Tr, obj_r, _ = load_instance(root, split, int(r["scene_id"]), int(r["im_id"]),
                                          int(r.get("gt_id", 0)), p.get("ref_mask"))
        obj_id = int(p["obj_id"])
        if obj_q != obj_id or obj_r != obj_id:
            raise InputError(f"pairs: pair {i} names object {obj_id} but the annotations hold {obj_q} / {obj_r}")
        asset = load_model(str(root), obj_id)
        syms = symmetry_transforms(asset.symmetries_discrete, asset.symmetries_continuous)
        mesh_m = root / "models_m" / f"obj_{obj_id:06d}.ply"
        if not mesh_m.exists():
            from regtool.data.pair_types import mesh_file

            mesh_m = mesh_file(asset)
        out.append(Pair(pair_id=str(p.get("pair_id", f"pair_{i:06d}")), query=query, ref=ref, T_query_m2c=Tq,
                        T_ref_m2c=Tr, obj_id=str(p.get("obj_name", asset.obj_id)),
                        model_points=asset.model_points(2000), diameter=asset.diameter, symmetries=syms,
                        mesh_path=str(mesh_m), protocol=str(p.get("protocol", "pair-list")),
                        rotation_deg=float(p.get("rotation_deg", symmetry_reduced_angle_deg(Tq, Tr, syms))),
                        query_visib_mask=visib_q,
                        meta={**p.get("meta", {}), "gt_R_deviation": _gt_deviation(root, split, q, r)}))
    return out


def bop_instances(root: str | os.PathLike, split: str = "test", min_visib: float = 0.5,
                  min_pixels: int = 300, targets_file: str | None = "test_targets_bop19.json") -> list[dict]:
    """All annotated instances of a BOP split usable as pair members:
    [{"scene_id", "im_id", "gt_id", "obj_id", "T_m2c" (4, 4) m}], restricted to the BOP19 test
    targets when that file exists and to visib_fract >= min_visib, px_count_visib >= min_pixels."""
    root = Path(root)
    allowed = None
    if targets_file and (root / targets_file).exists():
        allowed = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in read_test_targets(root, targets_file)}
    split_dir = root / split
    if not split_dir.is_dir():
        raise InputError(f"split: {split_dir} is not a directory")
    out = []
    for scene_dir in sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()):
        scene_id = int(scene_dir.name)
        _, gts, infos = _scene_cache(str(scene_dir))
        for im_id, lst in gts.items():
            for gt_id, gt in enumerate(lst):
                if allowed is not None and (scene_id, im_id, gt["obj_id"]) not in allowed:
                    continue
                info = infos.get(im_id, [{}] * len(lst))[gt_id] if infos else {}
                if info and (info.get("visib_fract", 1.0) < min_visib or info.get("px_count_visib", 1e9) < min_pixels):
                    continue
                out.append({"scene_id": scene_id, "im_id": im_id, "gt_id": gt_id, "obj_id": gt["obj_id"],
                            "T_m2c": gt["T_m2c"]})
    return out


def bop_protocol_pairs(root: str | os.PathLike, protocol: str, n_pairs: int, seed: int = 0,
                       split: str = "test", min_visib: float = 0.5, min_pixels: int = 300,
                       dilation_fraction=(0.05, 0.25), write_masks: bool = True) -> dict:
    """Build a pair list of a protocol from a real BOP dataset and write it (ROOT-independent
    masks go to ``ROOT/regtool_pairs/<protocol>_<seed>/``). Query and reference come from
    different scenes when the object appears in several, else from different images.
    Returns the pair-list dict (also written as pairs_<protocol>_<seed>.json next to the masks)."""
    from regtool.data.masks import challenging_dilation
    from regtool.data.pair_types import get_protocol
    from regtool.data.symmetry import symmetry_reduced_angle_deg, symmetry_transforms

    proto = get_protocol(protocol)
    root = Path(root)
    rng = np.random.default_rng([int(seed), 77])
    inst = bop_instances(root, split, min_visib, min_pixels)
    by_obj: dict[int, list[dict]] = {}
    for it in inst:
        by_obj.setdefault(it["obj_id"], []).append(it)
    info = read_models_info(root)
    out_dir = root / "regtool_pairs" / f"{protocol}_{seed}"
    pairs = []
    objs = sorted(o for o, lst in by_obj.items() if len(lst) >= 2)
    if not objs:
        raise InputError(f"{root}: no object has two usable instances in split '{split}'")
    refs = {o: by_obj[o][0] for o in objs}  # first-frame: first instance of each object
    attempts = 0
    while len(pairs) < n_pairs and attempts < 200 * n_pairs:
        attempts += 1
        o = objs[int(rng.integers(len(objs)))]
        lst = by_obj[o]
        syms = symmetry_transforms(info[o]["symmetries_discrete"], info[o]["symmetries_continuous"])
        r = refs[o] if proto.fixed_reference else lst[int(rng.integers(len(lst)))]
        q = lst[int(rng.integers(len(lst)))]
        if q is r or (q["scene_id"], q["im_id"]) == (r["scene_id"], r["im_id"]):
            continue
        if not proto.fixed_reference and q["scene_id"] == r["scene_id"] and len({i["scene_id"] for i in lst}) > 1:
            continue
        ang = symmetry_reduced_angle_deg(q["T_m2c"], r["T_m2c"], syms)
        if not proto.angle_range[0] <= ang <= proto.angle_range[1]:
            continue
        entry = {"pair_id": f"{protocol}_{seed}_{len(pairs):06d}", "protocol": protocol, "obj_id": int(o),
                 "query": {k: int(q[k]) for k in ("scene_id", "im_id", "gt_id")},
                 "ref": {k: int(r[k]) for k in ("scene_id", "im_id", "gt_id")}, "rotation_deg": ang}
        if proto.query_mask == "dilate" and write_masks:
            scene_dir = root / split / f"{q['scene_id']:06d}"
            mv = _read_image(_image_file(scene_dir, "mask_visib", f"{q['im_id']:06d}_{q['gt_id']:06d}"),
                             cv2.IMREAD_GRAYSCALE) > 0
            dil, radius = challenging_dilation(mv, rng, dilation_fraction)
            out_dir.mkdir(parents=True, exist_ok=True)
            rel = Path("regtool_pairs") / f"{protocol}_{seed}" / f"{entry['pair_id']}_query.png"
            cv2.imwrite(str(root / rel), dil.astype(np.uint8) * 255)
            entry["query_mask"] = str(rel)
            entry["meta"] = {"dilation_radius_px": radius}
        pairs.append(entry)
    data = {"format": PAIRS_FORMAT, "split": split, "pairs": pairs}
    _write_json(root / "regtool_pairs" / f"pairs_{protocol}_{seed}.json", data)
    return data
