import json

import numpy as np
import pytest

import regtool
from regtool.errors import InputError
from regtool.geometry.se3 import transform_points
from tests.conftest import make_box_depth


def _obs(**kw):
    depth, mask, K = make_box_depth()
    args = dict(rgb=np.full(depth.shape + (3,), 128, np.uint8), depth=depth, K=K, mask=mask, depth_scale=1.0)
    args.update(kw)
    return regtool.Observation(**args)


def test_input_error_is_a_value_error():
    assert issubclass(regtool.InputError, ValueError)


def test_backprojection_of_the_real_frame_lands_on_the_model(real_frame):
    """GT model points projected with K land inside the label; the back-projected masked depth
    lies near the posed model points (sensor noise of a few mm)."""
    from scipy.spatial import cKDTree

    f = real_frame
    for obj in f["objects"]:
        mask = f["label"] == obj["label_id"]
        obs = regtool.Observation(rgb=f["rgb"], depth=f["depth"], K=f["K"], mask=mask, depth_scale=f["depth_scale"])
        T = np.array(obj["T_model_to_camera"])
        pts_cam = transform_points(T, f["model_points"][obj["name"]])
        uv = pts_cam[:, :2] / pts_cam[:, 2:] * [f["K"][0, 0], f["K"][1, 1]] + f["K"][:2, 2]
        px = np.round(uv).astype(int)
        inside = mask[np.clip(px[:, 1], 0, 479), np.clip(px[:, 0], 0, 639)]
        # only the visible half of the model can be inside the visible label
        assert inside.mean() > 0.6, obj["name"]
        cloud = np.asarray(obs.to_point_cloud().points)
        d, _ = cKDTree(pts_cam).query(cloud)
        assert np.median(d) < 0.006, obj["name"]


def test_depth_scale_converts_units():
    depth_m, mask, K = make_box_depth()
    mm = np.round(depth_m * 1000).astype(np.uint16)
    a = regtool.Observation(depth=mm, K=K, mask=mask, depth_scale=0.001)
    b = regtool.Observation(depth=depth_m, K=K, mask=mask, depth_scale=1.0)
    assert np.allclose(a.depth_m, b.depth_m, atol=6e-4)


def test_nan_and_inf_depth_count_as_missing():
    depth, mask, K = make_box_depth()
    depth = depth.copy()
    depth[0, :] = np.nan
    depth[1, :] = np.inf
    obs = regtool.Observation(depth=depth, K=K, mask=mask, depth_scale=1.0)
    assert np.all(obs.depth_m[:2] == 0)
    assert np.isfinite(obs.depth_m).all()


@pytest.mark.parametrize("kwargs, field", [
    (dict(mask=np.zeros((240, 320), bool)), "mask"),
    (dict(mask=np.zeros((100, 100), bool)), "mask"),
    (dict(K=np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]).T), "K"),
    (dict(K=np.array([[-300.0, 0, 160], [0, 300, 120], [0, 0, 1]])), "K"),
    (dict(K=np.array([[np.nan, 0, 160], [0, 300, 120], [0, 0, 1]])), "K"),
    (dict(K=np.eye(2)), "K"),
    (dict(K=np.array([[1e-6, 0, 160], [0, 1e-6, 120], [0, 0, 1]])), "K"),   # the object km wide: not pixels
    (dict(depth_scale=0.001), "depth_scale"),       # float metres read as millimetres
    (dict(depth_scale=1000.0), "depth_scale"),      # Open3D's inverse convention
    (dict(depth_scale=-1.0), "depth_scale"),
    (dict(depth_scale=float("nan")), "depth_scale"),
    (dict(rgb=np.zeros((240, 320, 3), np.float32)), "rgb"),
    (dict(rgb=np.zeros((100, 320, 3), np.uint8)), "rgb"),
    (dict(depth=np.zeros((240, 320))), "depth"),
    (dict(depth=np.zeros((240, 320, 3))), "depth"),
    (dict(depth=np.full((240, 320), np.nan)), "depth"),
])
def test_bad_observation_input_raises_input_error_naming_the_field(kwargs, field):
    with pytest.raises(InputError, match=field):
        _obs(**kwargs)


def test_mask_accepts_0_255_and_bool():
    depth, mask, K = make_box_depth()
    a = regtool.Observation(depth=depth, K=K, mask=mask.astype(np.uint8) * 255, depth_scale=1.0)
    assert np.array_equal(a.mask, mask)
    b = regtool.Observation(depth=depth, K=K, mask=mask.astype(np.int32), depth_scale=1.0)
    assert np.array_equal(b.mask, mask)


def test_a_label_image_as_mask_is_refused_not_emptied():
    """Ids 0..n (n <= 127) are not a 0/255 mask: the threshold would keep no pixel."""
    depth, mask, K = make_box_depth()
    with pytest.raises(InputError, match=r"mask: values 0 to 3;.*labels == object_id"):
        regtool.Observation(depth=depth, K=K, mask=mask.astype(np.uint8) * 3, depth_scale=1.0)


def test_from_files_reads_png_npy_and_camera_json(tmp_path):
    import cv2

    depth_m, mask, K = make_box_depth()
    rgb = np.zeros(depth_m.shape + (3,), np.uint8)
    rgb[..., 0] = 200   # red in RGB
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(depth_m * 10000).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "mask.png"), mask.astype(np.uint8) * 255)
    np.save(tmp_path / "depth.npy", depth_m)
    # BOP camera.json: depth_scale is MILLIMETRES per unit (0.1 for YCB-V style 0.1 mm PNGs)
    (tmp_path / "camera.json").write_text(json.dumps({"cam_K": K.ravel().tolist(), "depth_scale": 0.1}))
    a = regtool.Observation.from_files(rgb=tmp_path / "rgb.png", depth=tmp_path / "depth.png",
                                       mask=tmp_path / "mask.png", K=tmp_path / "camera.json")
    assert a.depth_scale == pytest.approx(1e-4)
    assert a.rgb[0, 0, 0] == 200 and a.rgb[0, 0, 2] == 0
    assert np.allclose(a.depth_m[mask], depth_m[mask], atol=1e-4)
    b = regtool.Observation.from_files(depth=tmp_path / "depth.npy", mask=tmp_path / "mask.png",
                                       K=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    assert b.depth_scale == 1.0 and np.allclose(b.K, K)


def test_a_camera_json_path_is_a_K_for_the_constructor_too_with_its_depth_scale(tmp_path):
    depth_m, mask, K = make_box_depth()
    depth_01mm = np.round(depth_m * 10000).astype(np.uint16)
    (tmp_path / "camera.json").write_text(json.dumps({"cam_K": K.ravel().tolist(), "depth_scale": 0.1}))
    a = regtool.Observation(depth=depth_01mm, K=tmp_path / "camera.json", mask=mask)
    assert a.K.shape == (3, 3) and np.array_equal(a.K, K)
    assert a.depth_scale == pytest.approx(1e-4)   # the file's 0.1 mm per unit, in metres per unit
    assert np.allclose(a.depth_m[mask], depth_m[mask], atol=1e-4)
    b = regtool.Observation(depth=depth_01mm, K=str(tmp_path / "camera.json"), mask=mask, depth_scale=1e-4)
    assert b.depth_scale == 1e-4 and np.array_equal(b.K, K)          # a given depth_scale wins
    (tmp_path / "no_scale.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}))
    c = regtool.Observation(depth=np.round(depth_m * 1000).astype(np.uint16), K=tmp_path / "no_scale.json", mask=mask)
    assert c.depth_scale == 0.001 and np.allclose(c.K, K)           # no scale in the file: the default


@pytest.mark.parametrize("content,message", [
    (None, "does not exist"),
    ("{not json", "not valid JSON"),
    ("[1, 2, 3]", "holds a JSON list"),
    ('{"cam_K": [1, 2, 3]}', "cam_K is not 9 numbers"),
    ('{"width": 640}', "is not a camera object"),
    ('{"1": {"fx": 500}}', "has neither 'cam_K' nor fx/fy/cx/cy"),
    ('{"1": {"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1]}, "2": {}}', "holds several images"),
    ('{"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1], "depth_scale": "mm"}', "depth_scale must be a number"),
    ('{"cam_K": [500, 0, 320, 0, -500, 240, 0, 0, 1]}', "focal lengths must be positive"),
])
def test_a_bad_camera_json_as_K_is_an_input_error_naming_K(tmp_path, content, message):
    depth_m, mask, _ = make_box_depth()
    path = tmp_path / "camera.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError, match=f"^K: .*{message}"):
        regtool.Observation(depth=depth_m, K=path, mask=mask, depth_scale=1.0)


def test_from_files_missing_file_names_it(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        regtool.Observation.from_files(depth=tmp_path / "nope.png", K=np.eye(3))


def test_from_open3d_uses_float_metres_and_flags_grey():
    from regtool._o3d import o3d

    depth_m, mask, K = make_box_depth()
    depth_mm = np.round(depth_m * 1000).astype(np.uint16)
    colour = np.zeros(depth_m.shape + (3,), np.uint8)
    colour[..., 1] = 255
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(colour), o3d.geometry.Image(depth_mm))   # Open3D defaults: /1000, grey
    intr = o3d.camera.PinholeCameraIntrinsic(depth_m.shape[1], depth_m.shape[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    obs = regtool.Observation.from_open3d(rgbd, intr, mask=mask)
    assert obs.depth_scale == 1.0
    assert np.allclose(obs.depth_m[mask], depth_m[mask], atol=6e-4)
    assert obs.meta.get("rgb_is_grey") is True
    rgbd_colour = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(colour), o3d.geometry.Image(depth_mm), convert_rgb_to_intensity=False)
    obs2 = regtool.Observation.from_open3d(rgbd_colour, K, mask=mask)
    assert obs2.rgb[0, 0, 1] == 255 and "rgb_is_grey" not in obs2.meta


def test_crop_shifts_the_principal_point_and_keeps_points():
    obs = _obs()
    crop, offset = obs.crop(margin=0.1)
    a = np.asarray(obs.to_point_cloud().points)
    b = np.asarray(crop.to_point_cloud().points)
    assert np.allclose(np.sort(a, axis=0), np.sort(b, axis=0))
    assert np.allclose(crop.K[:2, 2], obs.K[:2, 2] - offset)
