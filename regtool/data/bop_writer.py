"""BOP format writer: ``BopWriter`` (scenes, models, pair lists) and the encoding of views and
pairs into file bytes (``encode_view``, ``encode_pair``) that render workers hand to it. Units and
layout as ``regtool.data.bop`` reads them (poses and models in mm, depth_scale mm per unit).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from regtool.data.asset import MeshAsset
from regtool.data.bop import _scene_cache, _write_json, load_model, pose_to_bop, read_json
from regtool.errors import InputError


def models_info_entry(asset: MeshAsset) -> dict:
    """BOP models_info entry (mm) of an asset: diameter, min/size per axis, symmetries."""
    lo, ext = asset.vertices.min(0) * 1e3, asset.extents * 1e3
    entry = {"diameter": asset.diameter * 1e3,
             "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
             "size_x": ext[0], "size_y": ext[1], "size_z": ext[2]}
    if asset.symmetries_discrete:
        disc = []
        for S in asset.symmetries_discrete:
            S = np.array(S, float)
            S[:3, 3] *= 1e3
            disc.append(S.reshape(-1).tolist())
        entry["symmetries_discrete"] = disc
    if asset.symmetries_continuous:
        entry["symmetries_continuous"] = [
            {"axis": list(map(float, c["axis"])), "offset": (np.asarray(c["offset"]) * 1e3).tolist()}
            for c in asset.symmetries_continuous]
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in entry.items()}


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


class BopWriter:
    """Incremental, resumable BOP writer. ``write_model`` once per object, ``add_image`` per view,
    ``flush`` to write the JSON files (existing JSON is loaded, so a rerun appends). rgb_format:
    colour images as "png" (lossless) or "jpg" (encode_view)."""

    def __init__(self, root: str | os.PathLike, split: str = "test", rgb_format: str = "png"):
        _check_rgb_format(rgb_format)
        self.root = Path(root)
        self.split = split
        self.rgb_format = rgb_format
        self.root.mkdir(parents=True, exist_ok=True)
        info_path = self.root / "models" / "models_info.json"
        self.models_info = read_json(info_path, "models_info") if info_path.exists() else {}
        self._scenes: dict[int, dict] = {}
        targets = self.root / "test_targets_bop19.json"
        self.targets = read_json(targets, "test_targets") if targets.exists() else []

    def write_model(self, obj_id: int, asset: MeshAsset) -> None:
        from regtool._o3d import o3d

        if str(obj_id) in self.models_info and (self.root / "models" / f"obj_{obj_id:06d}.ply").exists():
            return
        for folder, scale in (("models", 1000.0), ("models_m", 1.0)):
            (self.root / folder).mkdir(parents=True, exist_ok=True)
            mesh = asset.to_open3d()
            mesh.scale(scale, center=np.zeros(3))
            o3d.io.write_triangle_mesh(str(self.root / folder / f"obj_{obj_id:06d}.ply"), mesh)
        entry = models_info_entry(asset)
        entry["regtool_name"] = asset.obj_id
        self.models_info[str(obj_id)] = entry
        _write_json(self.root / "models" / "models_info.json", self.models_info)

    def _scene(self, scene_id: int) -> dict:
        if scene_id not in self._scenes:
            d = self.scene_dir(scene_id)
            self._scenes[scene_id] = {
                name: (read_json(d / f"{name}.json", name) if (d / f"{name}.json").exists() else {})
                for name in ("scene_camera", "scene_gt", "scene_gt_info")}
        return self._scenes[scene_id]

    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / f"{int(scene_id):06d}"

    def add_image(self, scene_id: int, im_id: int, rgb: np.ndarray, depth: np.ndarray,
                  depth_scale_m: float, K: np.ndarray, annotations: list[dict], target: bool = True) -> None:
        """rgb (H, W, 3) uint8 RGB; depth (H, W) uint16 raw units with depth_scale_m metres per unit
        (float metres are stored as uint16 in 0.1 mm); annotations: [{"obj_id", "T_m2c" (4, 4) m,
        "mask" amodal (H, W) bool, "mask_visib" (H, W) bool}]."""
        view = encode_view(rgb, depth, depth_scale_m, K, annotations, self.rgb_format)
        self.store_view(scene_id, im_id, view, [a["obj_id"] for a in annotations], target)

    def store_view(self, scene_id: int, im_id: int, view: "EncodedView", obj_ids: list[int],
                   target: bool = True) -> None:
        """Write an encoded view as image ``im_id`` of scene ``scene_id``; obj_ids: one BOP object
        id per annotation of the view."""
        d = self.scene_dir(scene_id)
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        name = f"{im_id:06d}"
        for other in {".png", ".jpg"} - {view.rgb_ext}:  # a resumed run written in the other format
            (d / "rgb" / f"{name}{other}").unlink(missing_ok=True)
        (d / "rgb" / f"{name}{view.rgb_ext}").write_bytes(view.rgb)
        (d / "depth" / f"{name}.png").write_bytes(view.depth)
        for gt_id, (amodal, visib) in enumerate(view.masks):
            (d / "mask" / f"{name}_{gt_id:06d}.png").write_bytes(amodal)
            (d / "mask_visib" / f"{name}_{gt_id:06d}.png").write_bytes(visib)
        sc = self._scene(scene_id)
        sc["scene_camera"][str(im_id)] = view.camera
        sc["scene_gt"][str(im_id)] = [{**pose, "obj_id": int(obj)} for pose, obj in zip(view.poses, obj_ids)]
        sc["scene_gt_info"][str(im_id)] = view.infos
        if target:
            self.targets = [t for t in self.targets if not (t["scene_id"] == scene_id and t["im_id"] == im_id)]
            for obj in sorted({int(o) for o in obj_ids}):
                n = sum(int(o) == obj for o in obj_ids)
                self.targets.append({"im_id": int(im_id), "inst_count": n, "obj_id": obj, "scene_id": int(scene_id)})

    def flush(self) -> None:
        for scene_id, sc in self._scenes.items():
            for name, data in sc.items():
                ordered = {k: data[k] for k in sorted(data, key=int)}
                _write_json(self.scene_dir(scene_id) / f"{name}.json", ordered)
        _write_json(self.root / "test_targets_bop19.json",
                    sorted(self.targets, key=lambda t: (t["scene_id"], t["im_id"], t["obj_id"])))
        _scene_cache.cache_clear()
        load_model.cache_clear()

    def write_pair(self, pair, index: int, bop_obj_id: int, query_scene_im=None, ref_scene_im=None) -> dict:
        """Write a Pair's two views (scene = object id, images 2 index and 2 index + 1), its query
        and reference masks under pair_masks/; return its pair-list entry."""
        return self.store_pair(encode_pair(pair, self.rgb_format), index, bop_obj_id, query_scene_im, ref_scene_im)

    def store_pair(self, pair: "EncodedPair", index: int, bop_obj_id: int, query_scene_im=None,
                   ref_scene_im=None) -> dict:
        """write_pair for a pair already encoded (encode_pair)."""
        entry = {"pair_id": pair.pair_id, "protocol": pair.protocol, "obj_id": int(bop_obj_id),
                 "obj_name": pair.obj_name, "rotation_deg": pair.rotation_deg, "meta": pair.meta}
        (self.root / "pair_masks").mkdir(parents=True, exist_ok=True)
        for side, default_im in (("query", 2 * index), ("ref", 2 * index + 1)):
            scene_id, im_id = (query_scene_im if side == "query" else ref_scene_im) or (bop_obj_id, default_im)
            view, input_mask = pair.views[side]
            self.store_view(scene_id, im_id, view, [bop_obj_id], target=(side == "query"))
            rel = Path("pair_masks") / f"{pair.pair_id}_{side}.png"
            (self.root / rel).write_bytes(input_mask)
            entry[side] = {"scene_id": int(scene_id), "im_id": int(im_id), "gt_id": 0}
            entry[f"{side}_mask"] = str(rel)
        return entry


# ------------------------------------------------------------------- encoding
RGB_FORMATS = ("png", "jpg")
JPEG_QUALITY = 95


@dataclass
class EncodedView:
    """One view as the bytes of its files and its BOP JSON entries, ready for BopWriter.store_view.
    rgb: PNG or JPEG bytes (extension rgb_ext); depth: uint16 PNG bytes; masks: per annotation
    (amodal, visible) PNG bytes; camera: its scene_camera entry; poses / infos: per annotation its
    scene_gt entry without "obj_id" and its scene_gt_info entry."""

    rgb: bytes
    rgb_ext: str
    depth: bytes
    masks: list
    camera: dict
    poses: list
    infos: list


@dataclass
class EncodedPair:
    """A Pair encoded for BopWriter.store_pair: views {"query" / "ref": (EncodedView, input mask
    PNG bytes)} and the scalar fields of its pair-list entry."""

    pair_id: str
    protocol: str
    obj_name: str
    rotation_deg: float
    meta: dict
    views: dict


def _check_rgb_format(rgb_format: str) -> None:
    if rgb_format not in RGB_FORMATS:
        raise InputError(f"rgb_format: expected one of {RGB_FORMATS}, got {rgb_format!r}")


def _encode(image: np.ndarray, ext: str = ".png", params: tuple = ()) -> bytes:
    ok, buf = cv2.imencode(ext, image, list(params))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 / uint16 array
        raise RuntimeError(f"{ext} encoding failed for an array of shape {image.shape}, {image.dtype}")
    return buf.tobytes()


def _mask_png(mask: np.ndarray) -> bytes:
    return _encode(mask.astype(np.uint8) * 255)


def encode_view(rgb: np.ndarray, depth: np.ndarray, depth_scale_m: float, K: np.ndarray,
                annotations: list[dict], rgb_format: str = "png") -> EncodedView:
    """The files and JSON entries of one view (arguments as BopWriter.add_image; "obj_id" of the
    annotations is not used). rgb_format "png" (lossless) or "jpg" (quality JPEG_QUALITY, as BOP's
    PBR training images)."""
    _check_rgb_format(rgb_format)
    if np.issubdtype(depth.dtype, np.floating):
        metres = np.where(np.isfinite(depth), depth * depth_scale_m, 0)
        depth, depth_scale_m = np.clip(np.round(metres * 1e4), 0, 65535).astype(np.uint16), 1e-4
    params = (cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY) if rgb_format == "jpg" else ()
    rgb_bytes = _encode(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), "." + rgb_format, params)
    valid = depth > 0
    masks, poses, infos = [], [], []
    for ann in annotations:
        m, mv = ann["mask"], ann["mask_visib"]
        masks.append((_mask_png(m), _mask_png(mv)))
        poses.append(pose_to_bop(ann["T_m2c"]))
        n_all = int(m.sum())
        infos.append({"bbox_obj": _bbox(m), "bbox_visib": _bbox(mv), "px_count_all": n_all,
                      "px_count_valid": int((m & valid).sum()), "px_count_visib": int(mv.sum()),
                      "visib_fract": float(mv.sum() / n_all) if n_all else 0.0})
    camera = {"cam_K": np.asarray(K, float).reshape(-1).tolist(), "depth_scale": float(depth_scale_m * 1e3)}
    return EncodedView(rgb_bytes, "." + rgb_format, _encode(depth.astype(np.uint16)), masks, camera, poses, infos)


def encode_pair(pair, rgb_format: str = "png") -> EncodedPair:
    """Encode a Pair's two views, their ground truth and input masks (for BopWriter.store_pair)."""
    meta = {k: (float(v) if isinstance(v, (float, np.floating)) else v)
            for k, v in pair.meta.items() if not isinstance(v, np.ndarray)}
    views = {}
    for side, obs, T, visib in (("query", pair.query, pair.T_query_m2c, pair.query_visib_mask),
                                ("ref", pair.ref, pair.T_ref_m2c, None)):
        mask_visib = obs.mask if visib is None else visib
        amodal = pair.meta.get(f"{side}_mask_amodal", mask_visib)
        view = encode_view(obs.rgb, obs.depth, obs.depth_scale, obs.K,
                           [{"T_m2c": T, "mask": amodal | mask_visib, "mask_visib": mask_visib}], rgb_format)
        views[side] = (view, _mask_png(obs.mask))
    return EncodedPair(pair.pair_id, pair.protocol, pair.obj_id, float(pair.rotation_deg), meta, views)


# -------------------------------------------------------------------------- pairs
