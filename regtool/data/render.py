"""CPU renderer on Open3D's RaycastingScene (no OpenGL).

Camera convention: OpenCV pinhole, x right, y down, z forward; pixel (u, v) integer coordinates
are pixel centres, so the ray of pixel (u, v) is K^-1 [u, v, 1] and, with that un-normalised
direction (z = 1), the ray parameter of a hit IS its depth z in metres.
Only the rays inside the projected convex hull of some object are cast; the table plane is analytic.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from regtool._o3d import o3d
from regtool.data.asset import MeshAsset

LABEL_NONE = -2
LABEL_PLANE = -1
CAST_THREADS = 0  # threads of one ray cast (0: Open3D's default, all cores); results do not depend on it


# ----------------------------------------------------------------------------- rays
def pixel_grid(roi: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """roi (x0, y0, x1, y1), x1/y1 exclusive -> (v (N,), u (N,)) int pixel indices, row-major."""
    x0, y0, x1, y1 = roi
    v, u = np.mgrid[y0:y1, x0:x1]
    return v.ravel(), u.ravel()


def ray_directions(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) pixel coords -> (N, 3) float64 camera-frame directions K^-1 [u, v, 1] (z = 1)."""
    d = np.empty((len(u), 3))
    d[:, 0] = (u - K[0, 2]) / K[0, 0]
    d[:, 1] = (v - K[1, 2]) / K[1, 1]
    d[:, 2] = 1.0
    return d


def projected_roi(points_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                  pad: int = 2) -> tuple[int, int, int, int] | None:
    """Image box (x0, y0, x1, y1) covering (N, 3) camera-frame points; the full image when a point
    is behind the camera, None when the box misses the image."""
    if np.any(points_cam[:, 2] <= 1e-3):
        return 0, 0, width, height
    uv = points_cam[:, :2] / points_cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    x0 = max(0, int(np.floor(uv[:, 0].min())) - pad)
    y0 = max(0, int(np.floor(uv[:, 1].min())) - pad)
    x1 = min(width, int(np.ceil(uv[:, 0].max())) + pad + 1)
    y1 = min(height, int(np.ceil(uv[:, 1].max())) + pad + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def union_pixels(rois: list[tuple[int, int, int, int]], width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels inside any of the image boxes (x0, y0, x1, y1) -> (v (N,), u (N,)) int64, row-major:
    the subsequence of ``pixel_grid`` over the boxes' bounding box that lies in a box."""
    inside = np.zeros((height, width), bool)
    for x0, y0, x1, y1 in rois:
        inside[y0:y1, x0:x1] = True
    v, u = np.nonzero(inside)
    return v.astype(np.int64, copy=False), u.astype(np.int64, copy=False)


def silhouette_pixels(verts_cam: list[np.ndarray], K: np.ndarray, width: int, height: int,
                      pad: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose ray may hit one of the meshes -> (v (N,), u (N,)) int64, row-major.

    verts_cam: per mesh (V, 3) camera-frame vertices, metres (its convex hull's vertices are
    enough: MeshAsset.hull_vertex_ids). A ray through a pixel centre hits a
    mesh only inside the projection of one of its triangles, hence inside the convex hull of the
    projected vertices: that hull is rasterised (1/16 px vertex precision) and dilated by ``pad``
    px, which covers the rasteriser's edge rule. A mesh with a vertex at or behind the camera
    plane, or projecting beyond 2^15 px, falls back to its padded image box (projected_roi)."""
    import cv2

    inside = np.zeros((height, width), np.uint8)
    for vc in verts_cam:
        if len(vc) == 0:
            continue
        roi = projected_roi(_box_corners(vc), K, width, height, pad=pad)
        if roi is None:
            continue
        uv = None
        if np.all(vc[:, 2] > 1e-3):
            uv = vc[:, :2] / vc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            if np.abs(uv).max() >= 2 ** 15:
                uv = None
        if uv is None:
            x0, y0, x1, y1 = roi
            inside[y0:y1, x0:x1] = 1
            continue
        hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
        cv2.fillConvexPoly(inside, hull, 1, lineType=cv2.LINE_8, shift=4)
    if pad > 0:
        inside = cv2.dilate(inside, np.ones((2 * pad + 1, 2 * pad + 1), np.uint8))
    return _nonzero_pixels(inside)


def _nonzero_pixels(inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint8 -> (v (N,), u (N,)) int64 of its non-zero pixels, row-major (np.nonzero's
    order), searched only inside their bounding box."""
    import cv2

    x0, y0, w, h = cv2.boundingRect(inside)
    v, u = np.nonzero(inside[y0:y0 + h, x0:x0 + w])
    return v.astype(np.int64) + y0, u.astype(np.int64) + x0


_CORNER_BITS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], bool)


def _box_corners(vertices: np.ndarray) -> np.ndarray:
    """(V, 3) -> (8, 3) corners of their axis-aligned box, x slowest and z fastest."""
    return np.where(_CORNER_BITS, vertices.max(0), vertices.min(0))


def _cast(mesh_vertices: list[np.ndarray], mesh_triangles: list[np.ndarray], directions: np.ndarray) -> dict:
    """Cast rays from the camera origin. Returns numpy t_hit (N,), geometry_ids, primitive_ids, primitive_uvs."""
    scene = o3d.t.geometry.RaycastingScene()
    for verts, tris in zip(mesh_vertices, mesh_triangles):
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts, np.float32)),
                            o3d.core.Tensor(np.ascontiguousarray(tris, np.uint32)))
    rays = np.zeros((len(directions), 6), np.float32)
    rays[:, 3:] = directions
    ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=CAST_THREADS)
    return {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs")}


def _check_K(K, width, height):
    from regtool.errors import InputError

    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K: expected a finite (3, 3) intrinsics matrix with positive focal lengths, got {K.tolist()}")
    if int(width) <= 0 or int(height) <= 0:
        raise InputError(f"width/height: expected positive image size, got {width}x{height}")
    return K


def render_depth(mesh, T_model_to_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Depth image of a mesh. mesh: o3d.geometry.TriangleMesh (or MeshAsset), metres, model frame;
    T_model_to_cam (4, 4) metres; K (3, 3) pixels -> (height, width) float32 metres, 0 where no hit."""
    from regtool.geometry import check_transform

    K = _check_K(K, width, height)
    T = check_transform(T_model_to_cam, "T_model_to_cam")
    if isinstance(mesh, MeshAsset):
        verts, tris = mesh.vertices, mesh.triangles
    else:
        verts, tris = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    depth = np.zeros((height, width), np.float32)
    if len(tris) == 0:
        return depth
    verts_cam = verts @ T[:3, :3].T + T[:3, 3]
    roi = projected_roi(_box_corners(verts_cam), K, width, height)
    if roi is None:
        return depth
    v, u = pixel_grid(roi)
    hit = _cast([verts_cam], [tris], ray_directions(K, u, v))
    t = hit["t_hit"]
    ok = np.isfinite(t)
    depth[v[ok], u[ok]] = t[ok]
    return depth


# ---------------------------------------------------------------------------- scenes
@dataclass
class Lighting:
    """Directional lights in the camera frame. directions (L, 3): direction the light travels."""

    ambient: float = 0.45
    directions: np.ndarray = field(default_factory=lambda: np.array([[0.3, 0.5, 1.0]]))
    intensities: np.ndarray = field(default_factory=lambda: np.array([0.7]))
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    specular: float = 0.15
    shininess: float = 20.0


@dataclass
class Plane:
    """Table plane {p : normal . p = offset} in the camera frame (normal unit, pointing to the
    camera side), textured with ``texture`` repeated every ``tile_m`` metres."""

    normal: np.ndarray
    offset: float
    texture: np.ndarray | None = None
    tile_m: float = 0.3
    color: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.45, 0.4]))
    max_depth: float = 4.0


@dataclass
class SceneObject:
    asset: MeshAsset
    T_m2c: np.ndarray  # (4, 4) metres, model -> camera


@dataclass
class RenderedView:
    """Noise-free render. depth_m (H, W) float32 metres (0 = no surface); rgb (H, W, 3) uint8;
    mask_visib / mask_amodal (H, W) bool of the target; labels (H, W) int16 (object index,
    LABEL_PLANE, LABEL_NONE); visib_fract = visible / amodal target pixels; K (3, 3);
    T_m2c (4, 4) target pose, metres."""

    depth_m: np.ndarray
    rgb: np.ndarray
    mask_visib: np.ndarray
    mask_amodal: np.ndarray
    labels: np.ndarray
    visib_fract: float
    K: np.ndarray
    T_m2c: np.ndarray
    meta: dict = field(default_factory=dict)


def _shade(albedo, normals, view_dirs, lighting: Lighting):
    """Lambert + Blinn-Phong. albedo (N, 3), normals (N, 3) unit facing the camera, view_dirs (N, 3)
    unit from the camera to the point -> (N, 3) float32 linear colour."""
    nx, ny, nz = np.ascontiguousarray(normals.T, np.float32)   # per coordinate: (N,) rows
    vx, vy, vz = np.ascontiguousarray(view_dirs.T, np.float32)
    light = np.full(len(albedo), lighting.ambient, np.float32)
    spec = np.zeros(len(albedo), np.float32)
    for d, inten in zip(np.atleast_2d(lighting.directions), np.atleast_1d(lighting.intensities)):
        dx, dy, dz = (np.asarray(d, np.float64) / np.linalg.norm(d)).astype(np.float32)
        lam = nx * -dx
        lam -= ny * dy
        lam -= nz * dz
        np.maximum(lam, 0, out=lam)
        light += np.float32(inten) * lam
        if lighting.specular > 0:
            hx, hy, hz = -(dx + vx), -(dy + vy), -(dz + vz)   # half vector, unnormalised
            hn = nx * hx + ny * hy + nz * hz
            hn /= np.sqrt(hx * hx + hy * hy + hz * hz + np.float32(1e-12))
            np.maximum(hn, 0, out=hn)
            hn **= np.float32(lighting.shininess)
            hn *= np.float32(lighting.specular * inten)
            hn[lam <= 0] = 0
            spec += hn
    return albedo * (light[:, None] * np.asarray(lighting.color, np.float32)) + spec[:, None]


def _interpolate(values: np.ndarray, faces: np.ndarray, w0, w1, w2) -> np.ndarray:
    """Per-vertex (V, C) values at hits: w0 values[faces[:, 0]] + w1 ... + w2 ..., faces (N, 3),
    barycentric weights (N, 1) -> (N, C)."""
    out = w0 * values[faces[:, 0]]
    out += w1 * values[faces[:, 1]]
    out += w2 * values[faces[:, 2]]
    return out


def _plane_basis(n):
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _mod2_inplace(t: np.ndarray) -> None:
    """t <- np.mod(t, 2.0) bit for bit, for finite float32 t, ~40x faster than np.mod.

    t - 2 floor(t / 2) is exact for t >= 0 (Sterbenz) and for t < 0 is the same single rounding
    of the same real number as np.mod's fmod(t, 2) + 2; t / 2 is exact except for subnormal t,
    where a negative t can come out unchanged: np.mod gives t + 2 there, hence the fix-up."""
    k = np.multiply(t, 0.5, dtype=t.dtype)
    np.floor(k, out=k)
    k *= 2
    t -= k
    np.add(t, 2.0, out=t, where=t < 0)


def _render_plane(plane: Plane, K, W, H, lighting: Lighting, depth, rgb_lin, labels) -> None:
    """Analytic table plane written in place: exact depth per pixel; colour (texture and shading)
    evaluated on every second pixel and bilinearly upsampled (float32 broadcasting throughout)."""
    import cv2

    n = np.asarray(plane.normal, np.float64)
    nx, ny, nz = (float(c) for c in n)
    x = ((np.arange(W, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0]))[None, :]
    y = ((np.arange(H, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1]))[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = nx * x + ny * y
        z += nz
        np.divide(np.float32(plane.offset), z, out=z)
    ok = z > 0   # and finite: NaN and inf fail one of the two comparisons
    ok &= z < plane.max_depth
    np.copyto(depth, z, where=ok)
    np.copyto(labels, np.int16(LABEL_PLANE), where=ok)
    xs, ys = x[:, ::2], y[::2]
    zs = np.where(ok[::2, ::2], z[::2, ::2], 0)
    h2, w2 = zs.shape
    if plane.texture is not None:
        e1, e2 = _plane_basis(n)
        scale = 1.0 / plane.tile_m
        tu = (float(e1[0]) * xs + float(e1[1]) * ys + float(e1[2])) * zs * scale
        tv = (float(e2[0]) * xs + float(e2[1]) * ys + float(e2[2])) * zs * scale
        th, tw = plane.texture.shape[:2]
        # mirrored repeat (a triangle wave in [0, 1]) tiles any texture without seams
        for t, size in ((tu, tw), (tv, th)):  # (1 - |mod(t, 2) - 1|) * size - 0.5, in place
            _mod2_inplace(t)
            t -= 1
            np.abs(t, out=t)
            np.subtract(1, t, out=t)
            t *= size
            t -= 0.5
        alb = cv2.remap(np.ascontiguousarray(plane.texture, np.float32), tu, tv, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
    else:
        alb = np.broadcast_to(np.asarray(plane.color, np.float32), (h2, w2, 3))
    normal = [float(c) for c in (n if n[2] < 0 else -n)]  # facing the camera
    light = float(lighting.ambient)
    spec = np.zeros((h2, w2), np.float32)
    inv_len = 1.0 / np.sqrt(xs * xs + ys * ys + 1.0)
    for d, inten in zip(np.atleast_2d(lighting.directions), np.atleast_1d(lighting.intensities)):
        d = [float(c) for c in np.asarray(d, np.float64) / np.linalg.norm(d)]
        lam = max(0.0, -(normal[0] * d[0] + normal[1] * d[1] + normal[2] * d[2]))
        light += float(inten) * lam
        if lighting.specular > 0 and lam > 0:
            # Blinn-Phong half vector h = -(d + view); n . h / |h| per pixel, in place
            hx, hy = xs * inv_len, ys * inv_len
            hx += d[0]
            hy += d[1]
            hz = inv_len + d[2]
            hn = hx * -normal[0]
            hn -= hy * normal[1]
            hn -= hz * normal[2]
            hx *= hx
            hy *= hy
            hz *= hz
            hx += hy
            hx += hz
            np.sqrt(hx, out=hx)
            hn /= hx
            np.maximum(hn, 0, out=hn)
            hn **= float(lighting.shininess)
            hn *= float(lighting.specular * inten)
            spec += hn
    # alb * (light * colour) + spec, with the colour tiled along rows (the same float32 products,
    # ~3x faster than broadcasting over the length-3 channel axis)
    gain = np.tile(light * np.asarray(lighting.color, np.float32), w2)
    col = (np.reshape(alb, (h2, w2 * 3)) * gain).reshape(h2, w2, 3)
    col += spec[..., None]
    col = cv2.resize(np.ascontiguousarray(col, np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    cv2.copyTo(col, ok.view(np.uint8), rgb_lin)  # in place; ~3x faster than np.copyto(where=)


def render_scene(objects: list[SceneObject], K: np.ndarray, width: int, height: int,
                 plane: Plane | None = None, lighting: Lighting | None = None,
                 background: np.ndarray | None = None, target: int = 0) -> RenderedView:
    """Render objects (camera frame poses) over an optional analytic table plane.

    background: (H, W, 3) float32 [0, 1] image behind everything (None: mid grey).
    target: index into ``objects`` of the object whose visible/amodal masks are returned.
    """
    K = _check_K(K, width, height)
    lighting = lighting or Lighting()
    H, W = height, width
    depth = np.zeros((H, W), np.float32)
    labels = np.full((H, W), LABEL_NONE, np.int16)
    if background is None:
        rgb_lin = np.full((H, W, 3), 0.5, np.float32)
    else:
        rgb_lin = np.array(background, np.float32, copy=True)

    if plane is not None:
        _render_plane(plane, K, W, H, lighting, depth, rgb_lin, labels)

    verts_cam = [o.asset.transformed_vertices(o.T_m2c) for o in objects]
    amodal = np.zeros((H, W), bool)
    visib = np.zeros((H, W), bool)
    # Rays only inside some object's projected silhouette hull: the other pixels miss every object.
    v, u = silhouette_pixels([vc[o.asset.hull_vertex_ids] for vc, o in zip(verts_cam, objects)], K, W, H)
    if len(v):
        dirs = ray_directions(K, u, v)
        hit = _cast(verts_cam, [o.asset.triangles for o in objects], dirs)
        t = hit["t_hit"]
        flat = v * W + u
        current = depth.reshape(-1)[flat]
        obj_hit = np.isfinite(t) & ((current <= 0) | (t < current))
        idx = np.flatnonzero(obj_hit)
        gid = hit["geometry_ids"][idx].astype(np.int64)
        pid = hit["primitive_ids"][idx].astype(np.int64)
        bary = hit["primitive_uvs"][idx].astype(np.float64)
        th = t[idx].astype(np.float64)
        pix = flat[idx]
        depth.reshape(-1)[pix] = th
        labels.reshape(-1)[pix] = gid
        hit_dirs = dirs[idx]
        view_all = hit_dirs / np.linalg.norm(hit_dirs, axis=1, keepdims=True)
        albedo_all = np.empty((len(idx), 3), np.float32)
        normals_all = np.empty((len(idx), 3), np.float64)
        for g in np.unique(gid):
            sel = np.flatnonzero(gid == g)
            asset = objects[g].asset
            f = asset.triangles[pid[sel]]
            b_sel = bary[sel]
            a, b = b_sel[:, 0:1], b_sel[:, 1:2]
            w0 = 1 - a - b
            nm = _interpolate(asset.vertex_normals, f, w0, a, b)
            pm = _interpolate(asset.vertices, f, w0, a, b) if asset.mode == "triplanar" else None
            albedo_all[sel] = asset.albedo(pid[sel], b_sel, pm, nm)
            normals_all[sel] = nm @ objects[g].T_m2c[:3, :3].T
        normals_all /= np.maximum(np.linalg.norm(normals_all, axis=1, keepdims=True), 1e-12)
        flip = np.einsum("ij,ij->i", normals_all, view_all) > 0
        normals_all[flip] *= -1
        colors = _shade(albedo_all, normals_all, view_all, lighting)
        rgb_lin.reshape(-1, 3)[pix] = colors
        visib.reshape(-1)[pix[gid == target]] = True
        # Amodal mask: target-only rays where another object (or nothing in front) hid it.
        if 0 <= target < len(objects):
            amodal |= visib
            tgt_roi = projected_roi(_box_corners(verts_cam[target]), K, W, H)
            if tgt_roi is not None:
                tv, tu = pixel_grid(tgt_roi)
                lab = labels[tv, tu]
                need = (lab != target) & (lab >= 0)
                if need.any():
                    th2 = _cast([verts_cam[target]], [objects[target].asset.triangles],
                                ray_directions(K, tu[need], tv[need]))["t_hit"]
                    amodal[tv[need][np.isfinite(th2)], tu[need][np.isfinite(th2)]] = True
    n_amodal = int(amodal.sum())
    visib_fract = float(visib.sum()) / n_amodal if n_amodal else 0.0
    np.clip(rgb_lin, 0, 1, out=rgb_lin)  # (clip(rgb, 0, 1) * 255 + 0.5) -> uint8, in place
    rgb_lin *= 255
    rgb_lin += 0.5
    rgb = rgb_lin.astype(np.uint8)
    T_t = objects[target].T_m2c.copy() if objects else np.eye(4)
    return RenderedView(depth_m=depth, rgb=rgb, mask_visib=visib, mask_amodal=amodal, labels=labels,
                        visib_fract=visib_fract, K=K.copy(), T_m2c=T_t)
