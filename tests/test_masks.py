import numpy as np
import pytest

import regtool
from regtool.errors import InputError
from tests.conftest import make_box_depth


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def _box_of(mask, pad=5):
    ys, xs = np.nonzero(mask)
    return xs.min() - pad, ys.min() - pad, xs.max() + 1 + pad, ys.max() + 1 + pad


def test_mask_from_box_finds_a_rendered_box_in_front_of_a_plane():
    depth, gt, K = make_box_depth()
    obs = regtool.Observation(depth=depth, K=K, depth_scale=1.0)
    est = obs.mask_from_box(_box_of(gt, 6)).mask
    assert _iou(est, gt) > 0.85


@pytest.mark.parametrize("name, min_iou", [("009_gelatin_box", 0.85), ("061_foam_brick", 0.75)])
def test_mask_from_box_on_the_real_frame(real_frame, name, min_iou):
    f = real_frame
    obj = next(o for o in f["objects"] if o["name"] == name)
    gt = f["label"] == obj["label_id"]
    full = regtool.Observation(rgb=f["rgb"], depth=f["depth"], K=f["K"], depth_scale=f["depth_scale"])
    plain = full.mask_from_box(_box_of(gt)).mask
    refined = full.mask_from_box(_box_of(gt), grabcut=True).mask
    assert _iou(plain, gt) > min_iou
    assert _iou(refined, gt) > min_iou


def test_mask_from_box_rejects_empty_boxes():
    depth, gt, K = make_box_depth()
    obs = regtool.Observation(depth=depth, K=K, depth_scale=1.0)
    with pytest.raises(InputError, match="box"):
        obs.mask_from_box((10, 10, 11, 11))
    with pytest.raises(InputError, match="box"):
        obs.mask_from_box("big")
