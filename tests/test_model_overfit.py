"""A tiny model overfits one pair: the loss falls 10x and the pose error ends under 1 degree, on
most of several pairs and torch seeds (one seed alone could pass or fail by luck)."""
import pytest
import torch

from regtool.geometry.se3 import rotation_error_deg
from regtool.losses import compute_losses, fine_init_from_gt
from regtool.models.config import ModelConfig
from regtool.models.model import build_model
from tests._model_fixtures import one_thread, synthetic_pair_batch  # noqa: F401 (fixture)


pytestmark = pytest.mark.usefixtures("one_thread")


def _overfit(steps: int, seed: int):
    """Train a fresh tiny model (torch seed ``seed``) on pair ``seed`` for ``steps`` steps:
    (loss history, rotation error (deg) at inference, confidence at inference)."""
    torch.manual_seed(seed)
    cfg = ModelConfig.preset("tiny")
    model = build_model(cfg)
    batch = synthetic_pair_batch(cfg, seed=seed, same_samples=True)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(seed)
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
    return history, rotation_error_deg(out["T"][0].numpy(), T_gt), float(out["confidence"][0])


# Measured over seeds 0-19 (pair and torch seed alike, one thread): after 30 steps the loss had
# fallen 16-29x (10x is passed at 20-25 steps), the rotation error was under 0.001 deg and the
# confidence 1.0 on all 20; after 1 step the error is 4-150 deg. So 30 steps, and 2 of 3 seeds.
def test_tiny_model_overfits_one_pair_quickly():
    runs = [_overfit(30, seed) for seed in range(3)]
    summary = [(h[0] / h[-1], rot, conf) for h, rot, conf in runs]
    assert sum(h[-1] < h[0] / 10 for h, _, _ in runs) >= 2, summary
    assert sum(rot < 1.0 for _, rot, _ in runs) >= 2, summary
    assert sum(conf > 0.5 for _, _, conf in runs) >= 2, summary


# Measured over seeds 0-3: after 300 steps the loss had fallen 560-710x and the rotation error was
# under 0.001 deg on all 4 (after 200 steps: 450-470x).
@pytest.mark.slow
def test_tiny_model_overfits_one_pair_to_a_tiny_loss():
    runs = [_overfit(300, seed) for seed in range(3)]
    summary = [(h[0] / h[-1], rot) for h, rot, _ in runs]
    assert sum(h[-1] < h[0] / 100 for h, _, _ in runs) >= 2, summary
    assert sum(rot < 0.1 for _, rot, _ in runs) >= 2, summary
