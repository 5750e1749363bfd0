"""Synthetic RGB-D pairs (CPU ray casting), mesh sources, BOP reader/writer, pair protocols.

Modules: render (ray-cast renderer, ``render_depth``), scene (random scenes), sensor (noise
models), textures / primitives / objects (procedural objects), symmetry, mesh_sources (user and
pybullet meshes), masks (mask perturbations), pairs (Pair, protocols, ``load_pairs``),
view_cache (render once, pair many), dataset (torch Dataset), bop (BOP format), cli (``regtool render``).
"""
from regtool.data.pairs import PROTOCOLS, Pair, generate_pairs, load_pairs
from regtool.data.render import render_depth

__all__ = ["PROTOCOLS", "Pair", "generate_pairs", "load_pairs", "render_depth"]
