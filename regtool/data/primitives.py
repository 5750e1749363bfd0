"""Parametric primitive meshes with UVs, centred at the origin, axis of revolution z.

Each function returns a Part: vertices (V, 3), triangles (F, 3), uvs (V, 2) in [0, 1]. Caps of
revolution solids use polar UVs (u = angle, v = radius) so that textures that depend only on v
("bands", "plain") keep the rotational symmetry.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Part:
    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray
    revolution: bool = False  # symmetric about z (geometry only)

    def transformed(self, T: np.ndarray) -> "Part":
        return Part(self.vertices @ T[:3, :3].T + T[:3, 3], self.triangles, self.uvs, self.revolution)


def merge(parts: list[Part]) -> Part:
    verts, tris, uvs, off = [], [], [], 0
    for p in parts:
        verts.append(p.vertices)
        tris.append(p.triangles + off)
        uvs.append(p.uvs)
        off += len(p.vertices)
    return Part(np.concatenate(verts), np.concatenate(tris), np.concatenate(uvs))


def grid(fn, nu: int, nv: int) -> Part:
    """Surface sampled at u in [0, 1] (nu cells), v in [0, 1] (nv cells); fn(U, V) -> (X, Y, Z)."""
    u = np.linspace(0, 1, nu + 1)
    v = np.linspace(0, 1, nv + 1)
    U, V = np.meshgrid(u, v)  # (nv + 1, nu + 1)
    X, Y, Z = fn(U, V)
    verts = np.stack([X, Y, Z], -1).reshape(-1, 3)
    idx = np.arange((nv + 1) * (nu + 1)).reshape(nv + 1, nu + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return Part(verts, tris, np.stack([U.ravel(), V.ravel()], 1))


def _spow(x, e):
    return np.sign(x) * np.abs(x) ** e


def superquadric(a: float, b: float, c: float, e1: float = 1.0, e2: float = 1.0, n: int = 40) -> Part:
    """Superellipsoid with semi-axes a, b, c; e1 (latitude) and e2 (longitude) exponents (1 = ellipsoid)."""
    def fn(U, V):
        phi = U * 2 * np.pi - np.pi
        th = V * np.pi - np.pi / 2
        return (a * _spow(np.cos(th), e1) * _spow(np.cos(phi), e2),
                b * _spow(np.cos(th), e1) * _spow(np.sin(phi), e2),
                c * _spow(np.sin(th), e1))
    p = grid(fn, n, n // 2)
    p.revolution = abs(a - b) < 1e-9 and abs(e2 - 1) < 1e-9
    return p


def _disk(radius: float, z: float, n: int, profile=None) -> Part:
    def fn(U, V):
        phi = U * 2 * np.pi
        r = V * radius * (1.0 if profile is None else profile(phi))
        return r * np.cos(phi), r * np.sin(phi), np.full_like(U, z)
    return grid(fn, n, 2)


def frustum(r_bottom: float, r_top: float, height: float, n: int = 48) -> Part:
    """Truncated cone (cylinder when radii are equal, cone when r_top = 0), z in [-h/2, h/2]."""
    def side(U, V):
        phi = U * 2 * np.pi
        r = r_bottom + (r_top - r_bottom) * V
        return r * np.cos(phi), r * np.sin(phi), (V - 0.5) * height
    parts = [grid(side, n, 4)]
    for r, z in ((r_bottom, -height / 2), (r_top, height / 2)):
        if r > 1e-9:
            parts.append(_disk(r, z, n))
    p = merge(parts)
    p.revolution = True
    return p


def cylinder(radius: float, height: float, n: int = 48) -> Part:
    return frustum(radius, radius, height, n)


def cone(radius: float, height: float, n: int = 48) -> Part:
    return frustum(radius, 0.0, height, n)


def torus(major: float, minor: float, n: int = 48) -> Part:
    def fn(U, V):
        phi = U * 2 * np.pi
        th = V * 2 * np.pi
        r = major + minor * np.cos(th)
        return r * np.cos(phi), r * np.sin(phi), minor * np.sin(th)
    p = grid(fn, n, n // 2)
    p.revolution = True
    return p


def box(sx: float, sy: float, sz: float, n: int = 4) -> Part:
    """Axis-aligned box of size sx, sy, sz; each face a planar-UV grid."""
    half = np.array([sx, sy, sz]) / 2
    faces = []
    for axis in range(3):
        i, j = [k for k in range(3) if k != axis]
        for sign in (-1.0, 1.0):
            def fn(U, V, axis=axis, i=i, j=j, sign=sign):
                out = [None, None, None]
                out[axis] = np.full_like(U, sign * half[axis])
                out[i] = (U - 0.5) * 2 * half[i]
                out[j] = (V - 0.5) * 2 * half[j]
                return tuple(out)
            faces.append(grid(fn, n, n))
    return merge(faces)


def polygon_profile(n_sides: int):
    """Radial profile r(phi) in (0, 1] of a regular n-gon with circumradius 1."""
    def r(phi):
        k = 2 * np.pi / n_sides
        return np.cos(np.pi / n_sides) / np.cos(np.mod(phi, k) - np.pi / n_sides)
    return r


def harmonic_profile(rng: np.random.Generator, n_harmonics: int = 3, amplitude: float = 0.25):
    """Random star-shaped radial profile r(phi) = 1 + sum a_k cos(k phi + p_k), kept positive."""
    ks = rng.integers(2, 7, n_harmonics)
    amps = rng.uniform(0, amplitude, n_harmonics) / n_harmonics
    phases = rng.uniform(0, 2 * np.pi, n_harmonics)

    def r(phi):
        return 1.0 + sum(a * np.cos(k * phi + p) for k, a, p in zip(ks, amps, phases))
    return r


def extrusion(radius: float, height: float, profile, n: int = 96) -> Part:
    """Prism of a star-shaped profile radius * profile(phi), extruded along z in [-h/2, h/2]."""
    def side(U, V):
        phi = U * 2 * np.pi
        r = radius * profile(phi)
        return r * np.cos(phi), r * np.sin(phi), (V - 0.5) * height
    return merge([grid(side, n, 2), _disk(radius, -height / 2, n, profile),
                  _disk(radius, height / 2, n, profile)])
