"""Mesh sources other than the procedural generator: user meshes (PLY/OBJ, e.g. a BOP models/
folder in mm) and the meshes shipped in pybullet's ``pybullet_data`` (optional ``[train]`` extra).

Appearance: a mesh's own texture (UVs) or vertex colours are used when present; otherwise a
procedural texture is projected triplanarly, so untextured meshes are not single-colour blobs.
Splits for pybullet_data: random_urdfs 000-899 and most textured objects are "train"; random_urdfs
900-999 and the textured VALIDATION_TEXTURED ones are "val".
"""
from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np

from regtool.data.asset import MeshAsset
from regtool.data.textures import make_texture
from regtool.errors import InputError

MESH_SUFFIXES = (".ply", ".obj")
# soccerball.obj and textured_sphere_smooth.obj are left out: they do not load as closed meshes
TEXTURED_PYBULLET = ("duck.obj", "domino/domino.obj", "jenga/jenga.obj", "torus/torus_textured.obj",
                     "lego/lego.obj", "objects/mug.obj", "cube.obj")
VALIDATION_TEXTURED = ("duck.obj", "objects/mug.obj")


def _seed_of(name: str) -> int:
    return zlib.crc32(name.encode())


def load_mesh(path: str | os.PathLike, units: str = "auto", obj_id: str | None = None,
              detect_symmetry: bool = False, texture_seed: int | None = None) -> MeshAsset:
    """PLY/OBJ -> MeshAsset in metres. units: "m", "mm" or "auto" (mm when the extent exceeds 2)."""
    from regtool._o3d import o3d

    path = Path(path)
    if not path.exists():
        raise InputError(f"mesh: {path} does not exist")
    # post-processing loads the OBJ's texture images; a few files then lose their triangles
    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=True)
    if len(mesh.triangles) == 0:
        mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False)
    if len(mesh.triangles) == 0:
        raise InputError(f"mesh: {path} has no triangles (expected a PLY/OBJ triangle mesh)")
    verts = np.asarray(mesh.vertices, np.float64)
    if units not in ("auto", "m", "mm"):
        raise InputError(f"units: expected 'auto', 'm' or 'mm', got {units!r}")
    if units == "mm" or (units == "auto" and np.ptp(verts, axis=0).max() > 2.0):
        verts = verts * 1e-3
    tris = np.asarray(mesh.triangles)
    name = obj_id or path.stem
    kw: dict = {}
    uvs = np.asarray(mesh.triangle_uvs)
    if mesh.has_textures() and len(uvs) == 3 * len(tris) and len(mesh.textures) >= 1:
        tex = np.asarray(mesh.textures[0])
        if tex.size:
            tex = tex[..., :3].astype(np.float32) / (255.0 if tex.dtype == np.uint8 else 1.0)
            kw = {"mode": "texture", "triangle_uvs": uvs.reshape(-1, 3, 2).astype(np.float32), "texture": tex}
    if not kw and mesh.has_vertex_colors():
        kw = {"mode": "vertex", "vertex_colors": np.asarray(mesh.vertex_colors, np.float32)}
    if not kw:
        rng = np.random.default_rng(_seed_of(name) if texture_seed is None else texture_seed)
        kw = {"mode": "triplanar", "texture": make_texture(rng, str(rng.choice(["noise", "blobs", "stripes", "checkers", "label"])), 128),
              "triplanar_scale": float(1.0 / max(np.ptp(verts, axis=0).max(), 1e-3))}
    asset = MeshAsset(obj_id=name, vertices=verts, triangles=tris, source=str(path), **kw)
    if detect_symmetry:
        from regtool.data.symmetry import detect_symmetries

        asset.symmetries_discrete, asset.symmetries_continuous = detect_symmetries(asset)
    return asset


def load_mesh_folder(folder: str | os.PathLike, units: str = "auto", detect_symmetry: bool = True) -> list[MeshAsset]:
    """All PLY/OBJ meshes of a folder (sorted by name). A BOP models/ folder (models_info.json
    beside the meshes) is read in mm with its own symmetries."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"meshes: {folder} is not a directory")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise InputError(f"meshes: no .ply or .obj file in {folder}")
    info_path = folder / "models_info.json"
    if info_path.exists():
        from regtool.data.bop import read_models_info

        infos = read_models_info(folder.parent) if folder.name == "models" else None
        out = []
        for p in files:
            a = load_mesh(p, units="mm" if units == "auto" else units, obj_id=f"{folder.parent.name}_{p.stem}")
            oid = int(p.stem.split("_")[-1]) if p.stem.split("_")[-1].isdigit() else None
            if infos is not None and oid in infos:
                a.symmetries_discrete = infos[oid]["symmetries_discrete"]
                a.symmetries_continuous = infos[oid]["symmetries_continuous"]
            elif detect_symmetry:
                from regtool.data.symmetry import detect_symmetries

                a.symmetries_discrete, a.symmetries_continuous = detect_symmetries(a)
            out.append(a)
        return out
    return [load_mesh(p, units, detect_symmetry=detect_symmetry) for p in files]


def _normalised(asset: MeshAsset, rng: np.random.Generator) -> MeshAsset:
    """Centre at the box centre and scale the largest extent to 3-30 cm (log-uniform)."""
    v = asset.vertices - (asset.vertices.max(0) + asset.vertices.min(0)) / 2
    size = float(np.exp(rng.uniform(np.log(0.03), np.log(0.30))))
    factor = size / np.ptp(v, axis=0).max()
    asset.vertices = v * factor
    asset._diameter = None
    asset._hull_vertex_ids = None
    if asset.mode == "triplanar":
        asset.triplanar_scale = 1.0 / size
    return asset


def pybullet_data_path() -> Path:
    try:
        import pybullet_data
    except ImportError as exc:
        raise InputError("pybullet_data: install the optional [train] extra (pip install pybullet)") from exc
    return Path(pybullet_data.getDataPath())


def pybullet_meshes(split: str = "train", n_random: int | None = None, textured: bool = True,
                    detect_symmetry: bool = True) -> list[MeshAsset]:
    """pybullet_data meshes of a split as MeshAssets (centred, 3-30 cm, deterministic per file)."""
    root = pybullet_data_path()
    ids = range(0, 900) if split == "train" else range(900, 1000)
    files = [root / "random_urdfs" / f"{i:03d}" / f"{i:03d}.obj" for i in ids]
    files = [f for f in files if f.exists()][:n_random]
    if textured:
        names = [t for t in TEXTURED_PYBULLET if (t in VALIDATION_TEXTURED) == (split != "train")]
        files += [root / t for t in names if (root / t).exists()]
    out = []
    for f in files:
        rel = str(f.relative_to(root))
        a = load_mesh(f, units="m", obj_id="pybullet_" + rel.replace("/", "_").rsplit(".", 1)[0])
        a = _normalised(a, np.random.default_rng(_seed_of(rel)))
        a.source = f"pybullet_data/{rel}"
        if detect_symmetry:
            from regtool.data.symmetry import detect_symmetries

            a.symmetries_discrete, a.symmetries_continuous = detect_symmetries(a)
        out.append(a)
    return out
