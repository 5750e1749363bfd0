"""Reference-set pairs: a query view of an object from ANY side against K references of it spread
around the object (K = 1, 2, 4), each with its ground-truth object-to-camera pose, the setting of
``regtool.prepare_reference(refs, poses=...)``.

Reference k looks at the object from direction d_k (object frame, unit vector from the object's
centre to the camera): K = 1 one direction, K = 2 two opposite ones, K = 4 the vertices of a
regular tetrahedron, the whole set turned by a random rotation per pair; each camera gets a random
roll about its viewing axis. The query's direction is uniform on the sphere. A pair's
``rotation_deg`` is the gap to the NEAREST reference (the symmetry-reduced angle of the relative
rotation); ``pair.ref`` / ``T_ref_m2c`` are that reference, ``pair.meta["references"]`` all of them
as [(Observation, T_m2c (4, 4) metres)], in set order. Views are rendered as the view-pairs
protocol renders them (random scene, table, lights, distractors, the default sensor). Pair k is a
pure function of (seed, K, k).
"""
from __future__ import annotations

import numpy as np

from regtool.errors import InputError

SET_SIZES = (1, 2, 4)
SOURCE_PREFIX = "ref-set-"            # regtool bench --data ref-set-2
_SET_CODE = 7                         # seeds of these pairs: never those of a pair protocol


def set_directions(K: int) -> np.ndarray:
    """(K, 3) unit viewing directions of a K-reference set before its random turn (object frame)."""
    if K == 1:
        return np.array([[0.0, 0.0, 1.0]])
    if K == 2:
        return np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    if K == 4:
        v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    raise InputError(f"K: expected one of {SET_SIZES}, got {K!r}")


def rotation_looking_from(direction: np.ndarray, roll_rad: float) -> np.ndarray:
    """(3, 3) R_m2c of a camera on the object-frame unit vector ``direction`` (from the object's
    centre to the camera) looking at the centre, rolled by ``roll_rad`` about its viewing axis:
    the camera's z axis is -direction in the object frame (row 2 of R_m2c)."""
    from regtool.data.pairs import frame_with_z

    x, y, z = frame_with_z(-np.asarray(direction, dtype=np.float64)).T
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    return np.stack([c * x + s * y, -s * x + c * y, z])


def parse_source(source) -> int | None:
    """"ref-set-K" -> K (an InputError for a K not in SET_SIZES); anything else -> None."""
    if not (isinstance(source, str) and source.startswith(SOURCE_PREFIX)):
        return None
    try:
        K = int(source[len(SOURCE_PREFIX):])
    except ValueError:
        K = None
    if K not in SET_SIZES:
        raise InputError(f"data: {source!r}: reference sets are {[SOURCE_PREFIX + str(k) for k in SET_SIZES]}")
    return K


def render_set_pair(index: int, K: int, targets: list, distractors: list, seed: int = 0):
    """The index-th K-reference pair (see the module docstring) -> a Pair."""
    from regtool.data.pair_types import mesh_file
    from regtool.data.pairs import asset_symmetries, get_protocol, make_pair
    from regtool.data.scene import SceneConfig
    from regtool.data.sensor import SensorConfig
    from regtool.data.symmetry import symmetry_reduced_angle_deg
    from regtool.data.views import observe, render_target_view
    from regtool.geometry.se3 import random_rotation

    asset = targets[index % len(targets)]
    syms = asset_symmetries(asset)
    rng = np.random.default_rng([int(seed), _SET_CODE, int(K), int(index)])
    turn = random_rotation(rng)
    protocol = get_protocol("view-pairs")
    scene_cfg = SceneConfig(n_distractors=protocol.n_distractors, touching_prob=protocol.touching_prob)
    sensor = SensorConfig()
    ref_views = [render_target_view(asset, rotation_looking_from(turn @ d, rng.uniform(0, 2 * np.pi)), rng,
                                    distractors, scene_cfg) for d in set_directions(K)]
    d_q = rng.normal(size=3)
    q_view = render_target_view(asset, rotation_looking_from(d_q / np.linalg.norm(d_q), rng.uniform(0, 2 * np.pi)),
                                rng, distractors, scene_cfg)
    gaps = [symmetry_reduced_angle_deg(q_view.T_m2c, v.T_m2c, syms) for v in ref_views]
    nearest = int(np.argmin(gaps))
    pair = make_pair(f"{SOURCE_PREFIX}{K}_{seed}_{index:06d}", asset, q_view, ref_views[nearest], protocol, rng,
                     sensor, symmetries=syms, mesh_path=mesh_file(asset))
    references = [(pair.ref if k == nearest else observe(v, rng, sensor, v.mask_visib), v.T_m2c.copy())
                  for k, v in enumerate(ref_views)]
    pair.protocol = f"{SOURCE_PREFIX}{K}"
    pair.meta.update(references=references, nearest_reference=nearest, gaps_deg=[float(g) for g in gaps])
    return pair


def reference_set_pairs(K: int, n_pairs: int, seed: int = 0, split: str = "val", n_objects: int = 10,
                        n_distractor_objects: int = 8, first_object: int = 0) -> list:
    """n_pairs K-reference pairs over n_objects objects of a split (validation by default) from
    index ``first_object`` on; the next n_distractor_objects objects are the clutter."""
    from regtool.data.pairs import object_pool

    end = first_object + n_objects
    targets = object_pool(split, range(first_object, end))
    distractors = object_pool(split, range(end, end + n_distractor_objects), detect_symmetry=False)
    return [render_set_pair(i, K, targets, distractors, seed) for i in range(int(n_pairs))]
