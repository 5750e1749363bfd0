import cv2
import numpy as np
import pytest

import regtool
from regtool.preprocess import PreprocessOptions, depth_edge_mask, prepare_pair, prepare_view
from tests.conftest import make_box_depth


def _box_obs(mask_fn=None):
    depth, mask, K = make_box_depth()
    if mask_fn is not None:
        mask = mask_fn(mask)
    return regtool.Observation(depth=depth, K=K, mask=mask, depth_scale=1.0), mask


def test_erosion_removes_the_mask_boundary():
    obs, mask = _box_obs()
    n0 = len(prepare_view(obs, PreprocessOptions(erosion_px=0, edge_threshold_rel=0)).points)
    n2 = len(prepare_view(obs, PreprocessOptions(erosion_px=2, edge_threshold_rel=0)).points)
    expected = (cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0).sum()
    assert n0 == mask.sum() and n2 == expected


def test_flying_pixels_between_object_and_background_are_rejected():
    depth, mask, K = make_box_depth()
    ring = (cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) & ~mask
    depth = depth.copy()
    depth[ring] = 0.75        # mixed pixels halfway between the box (0.585 m) and the plane (0.9 m)
    wide = ring | mask
    obs = regtool.Observation(depth=depth, K=K, mask=wide, depth_scale=1.0)
    view = prepare_view(obs, PreprocessOptions(erosion_px=0, median_gate_rel=0))
    assert np.all(np.abs(view.points[:, 2] - 0.75) > 0.01)
    assert depth_edge_mask(depth, 0.03)[ring].mean() > 0.9


def test_reference_scale_sets_the_query_gate():
    """The same dilated query kept whole with a huge reference, gated with a small one."""
    obs_q, _ = _box_obs(lambda m: cv2.dilate(m.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0)
    small = prepare_view(obs_q, ref_extent=0.1)
    large = prepare_view(obs_q, ref_extent=2.0)
    assert small.points[:, 2].max() < 0.7 < large.points[:, 2].max()


def test_prepare_pair_uses_the_reference_extent():
    obs_r, _ = _box_obs()
    obs_q, _ = _box_obs(lambda m: cv2.dilate(m.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0)
    q, r = prepare_pair(obs_q, obs_r)
    assert r.extent == pytest.approx(np.linalg.norm(np.percentile(r.points, 98, 0) - np.percentile(r.points, 2, 0)))
    assert q.points[:, 2].max() < 0.7
