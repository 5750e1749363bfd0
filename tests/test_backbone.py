"""Image backbone (regtool.models.backbone) and crop utilities (regtool.models.crops)."""
import numpy as np
import pytest
import torch

from regtool.errors import InputError
from regtool.models.backbone import (
    build_backbone,
    efficientnet_lite0_weights_path,
    get_backbone,
    map_efficientnet_lite0_keys,
)
from regtool.models.crops import crop_view, masked_square_crop, sample_point_features, square_box

IMAGENET_CATS = range(281, 286)   # tabby, tiger cat, Persian, Siamese, Egyptian cat


@pytest.fixture(scope="module")
def effnet():
    torch.set_num_threads(1)
    return get_backbone("efficientnet_lite0")


def test_efficientnet_lite0_classifies_chelsea_as_a_cat(effnet):
    from skimage import data

    img = data.chelsea()
    crop = masked_square_crop(img, np.ones(img.shape[:2], bool), background="keep", pad_rel=0.0)
    probs = effnet.classify(crop.image[None]).softmax(-1)[0]
    assert int(probs.argmax()) in IMAGENET_CATS
    assert float(probs[list(IMAGENET_CATS)].sum()) > 0.5


def test_packaged_weights_map_onto_every_timm_key_exactly_once():
    import timm

    src = torch.load(efficientnet_lite0_weights_path(), map_location="cpu", weights_only=True)
    net = timm.create_model("tf_efficientnet_lite0", pretrained=False)
    mapped = map_efficientnet_lite0_keys(src, net)
    assert len(mapped) == len(src)                       # no two source keys collide
    assert set(mapped) == set(net.state_dict())          # nothing missing, nothing unexpected
    for key, value in mapped.items():
        assert value.shape == net.state_dict()[key].shape, key
    # spot checks by hand: first block is depthwise-separable, block 1 the first inverted residual
    assert torch.equal(mapped["blocks.0.0.conv_dw.weight"], src["_blocks.0._depthwise_conv.weight"])
    assert torch.equal(mapped["blocks.1.0.conv_pwl.weight"], src["_blocks.1._project_conv.weight"])
    assert torch.equal(mapped["blocks.6.0.conv_pw.weight"], src["_blocks.15._expand_conv.weight"])
    assert torch.equal(mapped["classifier.bias"], src["_fc.bias"])


def test_token_grid_is_14x14_with_40_112_320_channels_for_224_crops(effnet):
    assert effnet.stride == 16 and effnet.stage_dims == (40, 112, 320) and effnet.out_dim == 472
    tokens = effnet(torch.rand(2, 3, 224, 224))
    assert tokens.shape == (2, 472, 14, 14)
    assert torch.isfinite(tokens).all()
    # each stage is unit-norm per token
    norms = torch.stack([blk.norm(dim=1) for blk in tokens.split(effnet.stage_dims, dim=1)])
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4)


def test_backbone_stays_frozen_and_in_eval_mode_after_train(effnet):
    effnet.train()
    assert not effnet.training and not any(m.training for m in effnet.modules())
    assert not any(p.requires_grad for p in effnet.parameters())
    x = torch.rand(1, 3, 224, 224)
    assert torch.equal(effnet(x), effnet(x))


def test_tokens_of_identical_images_are_identical_and_differ_for_other_images(effnet):
    a, b = torch.rand(1, 3, 224, 224), torch.rand(1, 3, 224, 224)
    tokens = effnet(torch.cat([a, a, b]))
    assert torch.allclose(tokens[0], tokens[1], atol=1e-5)
    assert not torch.allclose(tokens[0], tokens[2], atol=1e-2)


def test_bad_backbone_inputs_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="unknown backbone"):
        build_backbone("resnet50")
    with pytest.raises(InputError, match="does not exist"):
        build_backbone("efficientnet_lite0", weights=tmp_path / "missing.pth")
    with pytest.raises(InputError, match="local checkpoint"):
        build_backbone("dinov3_vitb16")
    bad = tmp_path / "bad.pth"
    torch.save({"conv_stem.weight": torch.zeros(1)}, bad)
    with pytest.raises(InputError, match="backbone_weights"):
        build_backbone("efficientnet_lite0", weights=bad)
    with pytest.raises(InputError, match="images"):
        build_backbone("efficientnet_lite0", weights="random")(torch.rand(1, 224, 224))


SMALL_VIT = dict(depth=1, embed_dim=48, num_heads=2)


@pytest.mark.parametrize("name, grid", [("dinov2_vits14", 16), ("dinov3_vits16", 14)])
def test_vit_loads_from_a_local_checkpoint_and_reproduces_its_tokens(tmp_path, name, grid):
    torch.manual_seed(0)
    source = build_backbone(name, weights="random", **SMALL_VIT)
    path = tmp_path / f"{name}.pth"
    torch.save(source.net.state_dict(), path)
    torch.manual_seed(1)   # a different random init that the checkpoint must overwrite
    loaded = build_backbone(name, weights=path, **SMALL_VIT)
    x = torch.rand(2, 3, 224, 224)
    tokens = loaded(x)
    assert loaded.out_dim == 48 and loaded.stride == 224 // grid
    assert tokens.shape == (2, 48, grid, grid)
    assert torch.allclose(tokens, source(x), atol=1e-5)
    wrong = build_backbone(name, weights="random", depth=2, embed_dim=48, num_heads=2)
    torch.save(wrong.net.state_dict(), path)
    with pytest.raises(InputError, match="backbone_weights"):
        build_backbone(name, weights=path, **SMALL_VIT)


# ----------------------------------------------------------------------------- crops

def _ramp_image(h=120, w=160):
    """RGB where R encodes the column and G the row linearly (bilinear warps reproduce it)."""
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([u * 255.0 / (w - 1), v * 255.0 / (h - 1), np.full_like(u, 128.0)], -1).round().astype(np.uint8)



def test_a_seeded_model_gets_the_same_weights_whether_its_backbone_was_cached_or_built():
    """Building (and caching) the backbone leaves torch's seed where it was: the model after
    torch.manual_seed is the same with a cold and a warm backbone cache."""
    from regtool.models import backbone as backbone_module
    from regtool.models.config import ModelConfig
    from regtool.models.model import build_model

    def seeded_weights():
        torch.manual_seed(0)
        return build_model(ModelConfig.preset("tiny").replace(use_fine=False)).state_dict()

    backbone_module._cached.cache_clear()
    cold = seeded_weights()
    warm = seeded_weights()
    assert cold.keys() == warm.keys() and all(torch.equal(cold[k], warm[k]) for k in cold)

def test_square_box_is_centred_on_the_mask_with_padding():
    mask = np.zeros((100, 100), bool)
    mask[20:40, 10:70] = True                 # rows 20..39, cols 10..69: 60 wide, 20 high
    x0, y0, side = square_box(mask, pad_rel=0.5)
    assert side == pytest.approx(90.0)
    assert x0 + side / 2 == pytest.approx(39.5) and y0 + side / 2 == pytest.approx(29.5)


def test_crop_maps_each_point_pixel_to_where_its_colour_landed():
    img = _ramp_image()
    mask = np.zeros(img.shape[:2], bool)
    mask[30:90, 40:100] = True
    crop = masked_square_crop(img, mask, size=224, background="keep")
    pts = np.array([[40, 30], [99, 89], [70, 60], [55.5, 44.25]])
    uv = crop.to_crop(pts)
    sampled = sample_point_features(crop.image[None], torch.from_numpy(uv)[None], 224)[0].numpy()
    expected = np.stack([pts[:, 0] / 159, pts[:, 1] / 119], 1)
    assert np.allclose(sampled[:, :2], expected, atol=2.5 / 255)
    # the mask's outer pixel edges map inside the crop, with the padding on both sides
    assert np.all(uv > 0) and np.all(uv < 223)


def test_zero_background_blacks_out_pixels_outside_the_mask():
    img = np.full((100, 100, 3), 200, np.uint8)
    mask = np.zeros((100, 100), bool)
    mask[40:60, 40:60] = True
    crop = masked_square_crop(img, mask, size=64, pad_rel=1.0, background="zero", mask_dilate_px=0)
    assert float(crop.image[:, 32, 32].min()) == pytest.approx(200 / 255, abs=1e-6)
    assert float(crop.image[:, 2, 2].max()) == 0.0
    kept = masked_square_crop(img, mask, size=64, pad_rel=1.0, background="keep")
    assert float(kept.image[:, 2, 2].min()) == pytest.approx(200 / 255, abs=1e-6)


def test_crop_view_gives_crop_pixels_for_every_point():
    from regtool.preprocess import PreparedView

    img = _ramp_image()
    mask = np.zeros(img.shape[:2], bool)
    mask[10:50, 20:30] = True
    v, u = np.nonzero(mask)
    view = PreparedView(points=np.zeros((len(u), 3)), pixels=np.stack([u, v], 1).astype(float),
                        mask=mask, rgb=img)
    crop = crop_view(view)
    assert crop.uv.shape == (len(u), 2)
    assert np.all((crop.uv >= 0) & (crop.uv <= 223))
    with pytest.raises(InputError, match="rgb"):
        crop_view(PreparedView(points=np.zeros((5, 3))))


def test_sample_point_features_returns_tokens_at_their_centres_and_averages_between():
    tokens = torch.randn(2, 5, 14, 14)
    uv = torch.tensor([[7.5, 7.5], [23.5, 7.5], [7.5, 23.5], [15.5, 7.5]]).expand(2, 4, 2)
    feats = sample_point_features(tokens, uv, 224)
    assert feats.shape == (2, 4, 5)
    assert torch.allclose(feats[:, 0], tokens[:, :, 0, 0], atol=1e-5)
    assert torch.allclose(feats[:, 1], tokens[:, :, 0, 1], atol=1e-5)
    assert torch.allclose(feats[:, 2], tokens[:, :, 1, 0], atol=1e-5)
    assert torch.allclose(feats[:, 3], 0.5 * (tokens[:, :, 0, 0] + tokens[:, :, 0, 1]), atol=1e-5)
    with pytest.raises(InputError, match="uv_crop"):
        sample_point_features(tokens, torch.zeros(2, 4, 3))


def test_folding_the_batch_norms_keeps_the_function_and_leaves_no_batch_norm():
    import copy

    import timm
    from timm.layers.norm_act import BatchNormAct2d

    from regtool.models.backbone import fold_batch_norms

    torch.manual_seed(0)
    net = timm.create_model("tf_efficientnet_lite0", pretrained=False).eval()
    for module in net.modules():           # statistics unlike the identity, so the fold has work to do
        if isinstance(module, BatchNormAct2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.3, 0.3)
    folded = fold_batch_norms(copy.deepcopy(net))
    assert not any(isinstance(m, BatchNormAct2d) for m in folded.modules())
    assert fold_batch_norms(folded) is folded           # folding twice changes nothing
    x = torch.rand(2, 3, 224, 224)
    with torch.no_grad():
        expected, got = net.forward_features(x), folded.forward_features(x)
    assert float((got - expected).abs().max()) < 1e-4 * float(expected.abs().max())
    # the shipped backbone is built folded
    assert not any(isinstance(m, BatchNormAct2d) for m in get_backbone("efficientnet_lite0").modules())


def test_zero_background_crop_equals_masking_the_whole_image_then_warping():
    # the crop masks only the pixels its warp reads; masking every pixel first gives the same crop
    import cv2

    from regtool.models.crops import _crop_affine

    rng = np.random.default_rng(3)
    for trial in range(40):
        img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
        mask = np.zeros((120, 160), bool)
        y, x = rng.integers(0, 120), rng.integers(0, 160)       # boxes cut by the image border too
        h, w = rng.integers(1, 70, 2)
        box = (slice(max(y - h, 0), y + h), slice(max(x - w, 0), x + w))
        mask[box] = rng.random((120, 160))[box] > 0.3
        mask[y, x] = True
        dilate, pad = int(rng.integers(0, 4)), float(rng.choice([0.0, 0.1, 1.0]))
        keep = mask if dilate == 0 else cv2.dilate(mask.astype(np.uint8), np.ones((2 * dilate + 1,) * 2, np.uint8)) > 0
        affine = _crop_affine(square_box(mask, pad), 64)
        expected = cv2.warpAffine(img * keep[..., None].astype(np.uint8), affine, (64, 64), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        crop = masked_square_crop(img, mask, size=64, pad_rel=pad, background="zero", mask_dilate_px=dilate)
        assert torch.equal(crop.image, torch.from_numpy(expected).permute(2, 0, 1).float() / 255.0)

