"""Random scenes around a target pose, all in the camera frame (metres).

A scene: camera intrinsics and image size, the target at a given model-to-camera rotation and a
random position in the view, a table plane touching the target's lowest point (normal tilted
towards the camera by a random elevation), distractors resting on the plane next to / touching the
target (sometimes between camera and target: partial occlusion), random lights and background.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from regtool.data.asset import MeshAsset
from regtool.data.render import Lighting, Plane, RenderedView, SceneObject, render_scene
from regtool.data.textures import make_texture, random_color, value_noise

IMAGE_SIZES = ((640, 480), (512, 384), (320, 240), (800, 600))


@dataclass
class SceneConfig:
    width: int = 640
    height: int = 480
    random_intrinsics: bool = True    # focal length / principal point jitter
    random_image_size: bool = False   # draw (width, height) from IMAGE_SIZES
    fx_range: tuple[float, float] = (520.0, 680.0)   # for 640 px width, scaled with the width
    object_pixels: tuple[float, float] = (0.2, 0.5)  # target diameter / min(width, height)
    depth_range: tuple[float, float] = (0.25, 1.6)   # metres
    elevation_deg: tuple[float, float] = (15.0, 80.0)
    table: bool = True
    n_distractors: tuple[int, int] = (0, 3)          # inclusive range
    touching_prob: float = 0.6                       # a distractor touches the target
    occluder_prob: float = 0.25                      # a distractor stands between camera and target
    distractor_scale: tuple[float, float] = (0.5, 1.3)  # distractor diameter / target diameter
    meta: dict = field(default_factory=dict)


@dataclass
class SceneSpec:
    objects: list  # SceneObject, target first
    K: np.ndarray
    width: int
    height: int
    plane: Plane | None
    lighting: Lighting
    background: np.ndarray

    def render(self) -> RenderedView:
        return render_scene(self.objects, self.K, self.width, self.height, self.plane,
                            self.lighting, self.background, target=0)


def sample_camera(rng: np.random.Generator, cfg: SceneConfig) -> tuple[np.ndarray, int, int]:
    """-> (K (3, 3), width, height)."""
    w, h = (cfg.width, cfg.height)
    if cfg.random_image_size:
        w, h = IMAGE_SIZES[int(rng.integers(len(IMAGE_SIZES)))]
    if cfg.random_intrinsics:
        fx = rng.uniform(*cfg.fx_range) * w / 640.0
        fy = fx * rng.uniform(0.99, 1.01)
        cx = w / 2 + rng.uniform(-0.03, 0.03) * w
        cy = h / 2 + rng.uniform(-0.03, 0.03) * h
    else:
        fx = fy = 0.5 * sum(cfg.fx_range) * w / 640.0
        cx, cy = (w - 1) / 2, (h - 1) / 2
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), w, h


def sample_lighting(rng: np.random.Generator) -> Lighting:
    n = int(rng.integers(1, 3))
    dirs = np.stack([rng.uniform(-1, 1, n), rng.uniform(-0.2, 1.0, n), rng.uniform(0.2, 1.0, n)], 1)
    tint = 1.0 + rng.uniform(-0.08, 0.08, 3)
    return Lighting(ambient=float(rng.uniform(0.25, 0.6)), directions=dirs,
                    intensities=rng.uniform(0.3, 0.8, n) / np.sqrt(n), color=tint,
                    specular=float(rng.uniform(0.0, 0.35)), shininess=float(rng.uniform(8, 40)))


def place_target(rng, asset: MeshAsset, R_m2c: np.ndarray, K, w, h, cfg: SceneConfig) -> np.ndarray:
    """(4, 4) model->camera pose: rotation R_m2c, centre at a random pixel and depth."""
    frac = rng.uniform(*cfg.object_pixels)
    z = K[0, 0] * asset.diameter / (frac * min(w, h))
    z = float(np.clip(z, *cfg.depth_range))
    u = rng.uniform(0.3, 0.7) * w
    v = rng.uniform(0.3, 0.7) * h
    T = np.eye(4)
    T[:3, :3] = R_m2c
    T[:3, 3] = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]) * z
    return T


def scaled_asset(asset: MeshAsset, factor: float) -> MeshAsset:
    """A copy of ``asset`` uniformly scaled about its model origin (shares appearance arrays)."""
    out = copy.copy(asset)
    out.vertices = asset.vertices * factor
    out._vertex_normals = asset.vertex_normals
    out._diameter = asset.diameter * factor
    out._hull_vertex_ids = asset.hull_vertex_ids
    out.symmetries_discrete = [np.block([[s[:3, :3], s[:3, 3:] * factor], [s[3:]]]) for s in asset.symmetries_discrete]
    out.symmetries_continuous = [{"axis": c["axis"], "offset": list(np.asarray(c["offset"]) * factor)}
                                 for c in asset.symmetries_continuous]
    out.triplanar_scale = asset.triplanar_scale / factor
    return out


def sample_table_normal(rng: np.random.Generator, cfg: SceneConfig) -> np.ndarray:
    """(3,) unit normal of the table plane in the camera frame, pointing up (away from the table,
    towards the camera's side): the camera looks down at an elevation drawn in cfg.elevation_deg,
    rolled by up to 15 deg."""
    e = np.radians(rng.uniform(*cfg.elevation_deg))
    n = np.array([0.0, -np.cos(e), -np.sin(e)])
    roll = Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-15, 15))]).as_matrix()
    return roll @ n


def _rest_on_plane(asset: MeshAsset, T: np.ndarray, normal, offset) -> np.ndarray:
    verts = asset.transformed_vertices(T)
    T = T.copy()
    T[:3, 3] += normal * (offset - (verts @ normal).min())
    return T


def _slide_to_contact(target_scene, d_asset: MeshAsset, T_d: np.ndarray, direction: np.ndarray,
                      gap_m: float = 0.0005, iters: int = 3, max_move: float = np.inf) -> np.ndarray:
    """Move a distractor along -direction (in the table plane) until its surface is ``gap_m``
    from the target's: each step moves by the current vertex-to-target-surface distance, which
    never makes a vertex pass through the target."""
    from regtool._o3d import o3d

    T = T_d.copy()
    moved = 0.0
    verts_model = d_asset.vertices
    if len(verts_model) > 250:  # a fixed vertex subset is enough to find the contact
        verts_model = verts_model[np.linspace(0, len(verts_model) - 1, 250).astype(int)]
    for _ in range(iters):
        verts = (verts_model @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        dist = float(target_scene.compute_distance(o3d.core.Tensor(verts)).numpy().min())
        step = min(dist - gap_m, max_move - moved)
        if dist <= 2 * gap_m or step <= 0:
            break
        T[:3, 3] -= direction * step
        moved += step
    return T


def build_scene(rng: np.random.Generator, target: MeshAsset, R_m2c: np.ndarray,
                distractor_pool: list[MeshAsset], cfg: SceneConfig,
                table_normal: np.ndarray | None = None) -> SceneSpec:
    """Random scene with ``target`` at model-to-camera rotation R_m2c (objects[0] is the target).
    table_normal: (3,) unit camera-frame normal of the table plane (pointing up) to use instead
    of a random one (the target then rests on the plane as R_m2c puts it)."""
    K, w, h = sample_camera(rng, cfg)
    T_target = place_target(rng, target, R_m2c, K, w, h, cfg)
    objects = [SceneObject(target, T_target)]
    plane = None
    if cfg.table:
        if table_normal is not None:
            normal = np.asarray(table_normal, np.float64) / np.linalg.norm(table_normal)
            offset = float((target.transformed_vertices(T_target) @ normal).min())
        else:
            for _ in range(10):
                normal = sample_table_normal(rng, cfg)
                offset = float((target.transformed_vertices(T_target) @ normal).min())
                if offset < -0.1:
                    break
        plane = Plane(normal=normal, offset=offset,
                      texture=make_texture(rng, str(rng.choice(["noise", "stripes", "checkers", "plain", "blobs"])), 64),
                      tile_m=float(rng.uniform(0.08, 0.6)))
    n_d = int(rng.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1)) if distractor_pool else 0
    if n_d and plane is not None:
        center = T_target[:3, 3]
        e1 = np.cross(plane.normal, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(plane.normal, e1)
        to_cam = -center - (-center @ plane.normal) * plane.normal  # towards the camera, in the plane
        to_cam /= max(np.linalg.norm(to_cam), 1e-9)
        target_scene = None
        for i in range(n_d):
            d_asset = distractor_pool[int(rng.integers(len(distractor_pool)))]
            d_asset = scaled_asset(d_asset, rng.uniform(*cfg.distractor_scale) * target.diameter / d_asset.diameter)
            T_d = np.eye(4)
            T_d[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
            if i == 0 and rng.uniform() < cfg.occluder_prob:
                ang = rng.uniform(-0.5, 0.5)
                direction = np.cos(ang) * to_cam + np.sin(ang) * np.cross(plane.normal, to_cam)
                gap = rng.uniform(0.5, 1.0)
            else:
                ang = rng.uniform(0, 2 * np.pi)
                direction = np.cos(ang) * e1 + np.sin(ang) * e2
                gap = rng.uniform(0.45, 0.6) if rng.uniform() < cfg.touching_prob else rng.uniform(0.7, 1.6)
            touching = gap < 0.65
            if touching:  # start clear of the target, then slide into contact
                gap = 0.55
            dist = gap * (target.diameter + d_asset.diameter)
            T_d[:3, 3] = center + direction * dist
            T_d = _rest_on_plane(d_asset, T_d, plane.normal, plane.offset)
            if touching:
                if target_scene is None:
                    from regtool._o3d import o3d

                    target_scene = o3d.t.geometry.RaycastingScene()
                    target_scene.add_triangles(
                        o3d.core.Tensor(target.transformed_vertices(T_target).astype(np.float32)),
                        o3d.core.Tensor(target.triangles.astype(np.uint32)))
                T_d = _slide_to_contact(target_scene, d_asset, T_d, direction, max_move=0.8 * dist)
            objects.append(SceneObject(d_asset, T_d))
    t = value_noise(rng, 32, 3, 2)[..., None]
    c0, c1 = random_color(rng), random_color(rng)
    bg = cv2.resize((t * c0 + (1 - t) * c1).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return SceneSpec(objects, K, w, h, plane, sample_lighting(rng), bg)
