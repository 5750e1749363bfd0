"""A tiny model overfits one pair: the loss falls 10x and the pose error ends under 1 degree."""
import pytest
import torch

from regtool.geometry.se3 import rotation_error_deg
from regtool.losses import compute_losses, fine_init_from_gt
from regtool.models.config import ModelConfig
from regtool.models.model import build_model
from tests._model_fixtures import one_thread, synthetic_pair_batch  # noqa: F401 (fixture)


pytestmark = pytest.mark.usefixtures("one_thread")


def _overfit(steps: int):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny")
    model = build_model(cfg)
    batch = synthetic_pair_batch(cfg, same_samples=True)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    history = []
    for _ in range(steps):
        b = dict(batch, T_fine_init=fine_init_from_gt(batch, cfg.fine_init_rot_deg, cfg.fine_init_trans_rel, gen))
        losses = compute_losses(model(b, compute_poses=False), b, cfg)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        history.append(float(losses["total"].detach()))
    model.eval()
    with torch.inference_mode():
        out = model(batch)           # inference: the coarse pose seeds the fine stage
    T_gt = batch["T_ref_from_query"][0].numpy()
    return history, rotation_error_deg(out["T"][0].numpy(), T_gt), out


def test_tiny_model_overfits_one_pair_quickly():
    history, rot_err, out = _overfit(50)
    assert history[-1] < history[0] / 10
    assert rot_err < 1.0
    assert float(out["confidence"][0]) > 0.5


@pytest.mark.slow
def test_tiny_model_overfits_one_pair_to_a_tiny_loss():
    history, rot_err, _ = _overfit(300)
    assert history[-1] < history[0] / 100
    assert rot_err < 0.1
