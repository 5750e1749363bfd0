"""Real-reference pairs: a REAL query view against a REAL reference view of the same object, two
captures (two scenes) each with its mask and ground-truth pose. This is the single-reference
setting as a user meets it: the reference is one real capture, with every sensor artefact of one.

Folder layout (``data_samples/real/ycbv_pairs`` of the repository is one): one sub-folder per
frame, laid out as a real frame folder of ``regtool.data.real_query`` (``rgb.png``, ``depth.png``,
``scene.json`` with ``K``, ``depth_scale`` and per object ``name``, ``T_model_to_camera`` (4, 4)
metres model -> camera, ``mask``, ``mesh`` and ``model_points`` paths), and a ``pairs.json``::

    {"pairs": [{"object": "006_mustard_bottle", "query": "0001_000001", "reference": "0002_000020"}, ...]}

``query`` / ``reference`` name frame sub-folders (a relative path such as ``../other/0001_000001``
works too); ``object`` an object of both frames' ``scene.json``. Ground truth: T_ref_from_query =
T_ref_m2c @ inv(T_query_m2c). An entry may name several references, ``"references": [FRAME, ...]``,
for ``regtool.prepare_reference(refs, poses=...)``: its Pair's ``meta["references"]`` holds them all
as [(Observation, T_m2c)], ``ref`` the nearest one and ``rotation_deg`` the gap to it. A
``pairs.json`` whose entries name their views by folder (strings) is this format; a BOP pair list
(written by ``regtool render``) names them by ``{scene_id, im_id, gt_id}``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from regtool.errors import InputError

# The group of real pair lists in bench reports and their pair ids: not "real-reference", the
# rendered protocol that imitates them (regtool.data.pair_types.PROTOCOLS).
REAL_PAIRS_PROTOCOL = "real-vs-real"


def _pair_entries(folder: Path) -> list | None:
    try:
        entries = json.loads((folder / "pairs.json").read_text()).get("pairs")
    except (OSError, ValueError, AttributeError):
        return None
    return entries if isinstance(entries, list) else None


def is_real_pair_list(folder) -> bool:
    """True when ``folder/pairs.json`` lists real-reference pairs (views named by frame folder)."""
    entries = _pair_entries(Path(folder))
    return bool(entries) and all(isinstance(e, dict) and isinstance(e.get("query"), str) and _reference_frames(e)
                                 for e in entries)


def _reference_frames(entry: dict) -> list[str]:
    """The reference frame folders an entry names ("reference" or "references"); [] when malformed."""
    refs = entry.get("references", [entry.get("reference")])
    ok = isinstance(refs, list) and refs and all(isinstance(r, str) for r in refs)
    return list(refs) if ok else []


def real_reference_pairs(folder, n_pairs: int | None = None) -> list:
    """The Pairs of the real-reference pair list in ``folder`` (see the module docstring), the
    first ``n_pairs`` of them (default: all). Pair ids: real-vs-real_QUERY_REFERENCE_OBJECT;
    rotation_deg is the angle of the ground-truth relative rotation."""
    from regtool.data.pair_types import Pair
    from regtool.data.real_query import load_real_scene
    from regtool.geometry.se3 import rotation_angle_deg
    from regtool.observation import Observation

    folder = Path(folder)
    if not is_real_pair_list(folder):
        raise InputError(f"real pairs: {folder / 'pairs.json'} is not a real-reference pair list "
                         '(expected {"pairs": [{"object": NAME, "query": FRAME, "reference": FRAME}, ...]})')
    entries = _pair_entries(folder)
    entries = entries if n_pairs is None else entries[:int(n_pairs)]
    frames: dict[str, dict] = {}

    def view(frame: str, name: str):
        if frame not in frames:
            if not (folder / frame / "scene.json").is_file():
                raise InputError(f"real pairs: frame folder {folder / frame} (named in pairs.json) has no scene.json")
            frames[frame] = load_real_scene(folder / frame)
        scene = frames[frame]
        match = [o for o in scene["objects"] if o.name == name]
        if not match:
            raise InputError(f"real pairs: object {name!r} is not in {folder / frame / 'scene.json'} "
                             "with its mesh file and depth inside its mask")
        obj = match[0]
        obs = Observation(rgb=scene["rgb"], depth=scene["depth"], K=scene["K"], mask=obj.mask,
                          depth_scale=scene["depth_scale"])
        return obs, obj

    pairs = []
    for e in entries:
        name = str(e.get("object", ""))
        query, q_obj = view(e["query"], name)
        ref_frames = _reference_frames(e)
        refs = [view(frame, name) for frame in ref_frames]
        gaps = [rotation_angle_deg(r_obj.T_m2c[:3, :3] @ q_obj.T_m2c[:3, :3].T) for _, r_obj in refs]
        k = int(np.argmin(gaps))
        ref, r_obj = refs[k]
        label = ref_frames[0] if "reference" in e else "+".join(Path(f).name for f in ref_frames)
        meta = {"query_frame": e["query"], "reference_frame": ref_frames[k]}
        if "references" in e:
            meta.update(references=[(obs, obj.T_m2c.copy()) for obs, obj in refs], nearest_reference=k,
                        gaps_deg=[float(g) for g in gaps])
        pairs.append(Pair(pair_id=f"{REAL_PAIRS_PROTOCOL}_{Path(e['query']).name}_{label}_{name}", query=query, ref=ref,
                          T_query_m2c=q_obj.T_m2c.copy(), T_ref_m2c=r_obj.T_m2c.copy(), obj_id=name,
                          model_points=q_obj.model_points, diameter=q_obj.diameter, symmetries=np.eye(4)[None],
                          mesh_path=q_obj.mesh_path, protocol=REAL_PAIRS_PROTOCOL, rotation_deg=float(gaps[k]),
                          query_visib_mask=q_obj.mask.copy(), meta=meta))
    return pairs
