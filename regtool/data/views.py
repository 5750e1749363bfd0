"""One rendered view of a target and its sensor observation, shared by the pair protocols
(``regtool.data.pairs``) and the real-query pairs (``regtool.data.real_query``)."""
from __future__ import annotations

import numpy as np

from regtool.data.asset import MeshAsset
from regtool.data.render import RenderedView
from regtool.data.scene import SceneConfig, build_scene
from regtool.data.sensor import SensorConfig, apply_depth_effects, apply_rgb_effects, to_sensor_depth
from regtool.observation import Observation


def render_target_view(asset: MeshAsset, R_m2c: np.ndarray, rng: np.random.Generator,
                       distractor_pool: list[MeshAsset], scene_cfg: SceneConfig,
                       min_visib: float = 0.5, min_pixels: int = 300, max_tries: int = 12,
                       table_normal: np.ndarray | None = None) -> RenderedView:
    """Render the target at rotation R_m2c in a random scene, retrying scenes until the target's
    visible fraction >= min_visib and it covers >= min_pixels pixels. table_normal: (3,) unit
    camera-frame normal of the table plane (``build_scene``), None for a random one."""
    best = None
    for _ in range(max_tries):
        view = build_scene(rng, asset, R_m2c, distractor_pool, scene_cfg, table_normal).render()
        n = int(view.mask_visib.sum())
        if view.visib_fract >= min_visib and n >= min_pixels:
            return view
        if best is None or n * view.visib_fract > best[0]:
            best = (n * view.visib_fract, view)
    if best[1].mask_visib.sum() < 50:
        raise RuntimeError(f"{asset.obj_id}: could not render a view with a visible target")
    return best[1]


def observe(view: RenderedView, rng: np.random.Generator, sensor_cfg: SensorConfig,
            mask: np.ndarray) -> Observation:
    """Sensor effects applied to a noise-free render -> Observation (uint16 mm or float metres)."""
    depth_m = apply_depth_effects(view.depth_m, rng, sensor_cfg, rgb=view.rgb)
    if (depth_m[mask] > 0).sum() < 40:  # keep the Observation valid under heavy dropout
        depth_m = view.depth_m
    depth, scale = to_sensor_depth(depth_m, sensor_cfg)
    rgb = apply_rgb_effects(view.rgb, rng, sensor_cfg)
    return Observation(rgb=rgb, depth=depth, K=view.K, mask=mask, depth_scale=scale)
