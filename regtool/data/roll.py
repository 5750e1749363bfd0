"""Quarter turns of a camera about its optical axis: an Observation's images turned by np.rot90
with the intrinsics to match, i.e. what a camera rolled by k x 90 deg sees, exactly (no resampling).

``roll_observation(obs, k)`` -> (Observation, R4) with the rolled camera's points p' = R4 @ p;
``roll_query(pair, k)`` -> the Pair with its query seen so (its pose and visible mask to match),
for training on the in-plane turns a phone held in portrait against a landscape reference gives
(``DataConfig.query_roll``) and for measuring them (``examples/roll_study.py``).
"""
from __future__ import annotations

import copy

import numpy as np

# the camera frame after one quarter turn of the image counter-clockwise (np.rot90): x' = y, y' = -x
QUARTER_TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _turned(image, quarter_turns: int):
    return None if image is None else np.ascontiguousarray(np.rot90(image, quarter_turns))


def roll_observation(obs, quarter_turns: int):
    """An Observation turned counter-clockwise by quarter_turns x 90 deg -> (Observation, R4 (4, 4))
    with the rolled camera's points p' = R4 @ p (metres); the depth scale and meta are kept."""
    from regtool.observation import Observation

    k = int(quarter_turns) % 4
    K, R4 = np.asarray(obs.K, dtype=np.float64).copy(), np.eye(4)
    height, width = obs.depth.shape
    for _ in range(k):     # u' = v, v' = width - 1 - u
        K = np.array([[K[1, 1], 0.0, K[1, 2]], [0.0, K[0, 0], width - 1 - K[0, 2]], [0.0, 0.0, 1.0]])
        R4[:3, :3] = QUARTER_TURN @ R4[:3, :3]
        height, width = width, height
    rolled = Observation(rgb=_turned(obs.rgb, k), depth=_turned(obs.depth, k), K=K, mask=_turned(obs.mask, k),
                         depth_scale=obs.depth_scale, meta=dict(obs.meta))
    return rolled, R4


def roll_query(pair, quarter_turns: int):
    """A Pair (``regtool.data.pair_types``) whose query camera is rolled by quarter_turns x 90 deg:
    a copy with the turned query, its model-to-camera pose R4 @ T_query_m2c and visible mask."""
    from regtool.data.symmetry import symmetry_reduced_angle_deg

    out = copy.copy(pair)
    out.query, R4 = roll_observation(pair.query, quarter_turns)
    out.T_query_m2c = R4 @ np.asarray(pair.T_query_m2c, dtype=np.float64)
    out.query_visib_mask = _turned(pair.query_visib_mask, int(quarter_turns) % 4)
    out.rotation_deg = float(symmetry_reduced_angle_deg(out.T_query_m2c, out.T_ref_m2c, out.symmetries))
    out.meta = {**pair.meta, "query_roll_deg": 90 * (int(quarter_turns) % 4)}
    return out
