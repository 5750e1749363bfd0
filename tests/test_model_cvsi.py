"""CVSI blocks: shared vs separate cross-attention, on/off switch, IVSP-ready outputs."""
import torch

from regtool.models.cvsi import CVSI


def _tokens(seed, B=2, M=10, C=24):
    return torch.randn(B, M, C, generator=torch.Generator().manual_seed(seed))


def test_shared_cvsi_applies_the_same_module_both_ways():
    torch.manual_seed(0)
    cvsi = CVSI(24, 16, blocks=2, heads=4, ffn_mult=2, shared=True, gate_init=0.5)
    assert all(a is b for a, b in zip(cvsi.blocks_q, cvsi.blocks_r))
    a, b = _tokens(1), _tokens(2)
    out_a, out_b = cvsi(a, b)
    swap_b, swap_a = cvsi(b, a)
    assert torch.allclose(out_a, swap_a, atol=1e-6) and torch.allclose(out_b, swap_b, atol=1e-6)


def test_separate_cvsi_has_one_module_per_direction():
    torch.manual_seed(0)
    shared = CVSI(24, 16, blocks=2, heads=4, ffn_mult=2, shared=True)
    separate = CVSI(24, 16, blocks=2, heads=4, ffn_mult=2, shared=False, gate_init=0.5)
    assert all(a is not b for a, b in zip(separate.blocks_q, separate.blocks_r))
    n_block = sum(p.numel() for p in shared.blocks_q.parameters())
    assert sum(p.numel() for p in separate.parameters()) == sum(p.numel() for p in shared.parameters()) + n_block
    a, b = _tokens(1), _tokens(2)
    out_a, _ = separate(a, b)
    _, swap_a = separate(b, a)
    assert not torch.allclose(out_a, swap_a, atol=1e-4)


def test_cvsi_output_depends_on_the_other_view_and_off_switch_only_projects():
    torch.manual_seed(0)
    cvsi = CVSI(24, 16, blocks=1, heads=4, ffn_mult=2, gate_init=0.5)
    a = _tokens(1)
    assert not torch.allclose(cvsi(a, _tokens(2))[0], cvsi(a, _tokens(3))[0], atol=1e-4)
    off = CVSI(24, 16, blocks=3, heads=4, ffn_mult=2, enabled=False)
    assert len(off.blocks_q) == 0
    assert torch.allclose(off(a, _tokens(2))[0], off.project(a))


def test_gated_cvsi_is_the_identity_at_initialisation_and_projection_is_normalised():
    torch.manual_seed(0)
    cvsi = CVSI(24, 16, blocks=3, heads=4, ffn_mult=2)             # gates start at 0
    a, b = _tokens(1), _tokens(2)
    out_a, out_b = cvsi(a, b)
    assert torch.equal(out_a, cvsi.project(a)) and torch.equal(out_b, cvsi.project(b))
    x0 = cvsi.project(a)
    assert torch.allclose(x0.mean(-1), torch.zeros(2, 10), atol=1e-5)   # LayerNorm'd tokens
    assert torch.allclose(x0.var(-1, unbiased=False), torch.ones(2, 10), atol=1e-3)
    legacy = CVSI(24, 16, blocks=1, heads=4, ffn_mult=2, gate_init=None, input_norm=False)
    assert legacy.input_norm is None and legacy.blocks_q[0].gate_att is None
    assert not torch.allclose(legacy(a, b)[0], legacy.project(a), atol=1e-3)


def test_model_with_cvsi_on_equals_cvsi_off_at_initialisation():
    """Same weights everywhere else: switching CVSI on changes no output until training opens the gates."""
    from regtool.models.config import ModelConfig
    from regtool.models.model import build_model
    from tests._model_fixtures import synthetic_pair_batch

    cfg = ModelConfig.preset("tiny").replace(backbone_dim=472)
    torch.manual_seed(0)
    off = build_model(cfg.replace(use_cvsi=False)).eval()
    on = build_model(cfg.replace(use_cvsi=True)).eval()
    missing, unexpected = on.load_state_dict(off.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("cvsi.blocks") for k in missing)
    batch = synthetic_pair_batch(cfg, seed=0)
    with torch.no_grad():
        out_on, out_off = on(batch, seed=0), off(batch, seed=0)
    for a, b in zip(out_on["coarse"], out_off["coarse"]):
        assert torch.equal(a["logits"], b["logits"])
    assert torch.equal(out_on["T"], out_off["T"])


def test_ivsp_gradient_trains_the_cvsi_blocks_but_not_the_shared_projection():
    from regtool.losses.targets import compute_losses
    from regtool.models.config import ModelConfig
    from regtool.models.model import build_model
    from tests._model_fixtures import synthetic_pair_batch

    cfg = ModelConfig.preset("tiny").replace(backbone_dim=472, use_ragc=False)
    for detach in (True, False):
        torch.manual_seed(0)
        model = build_model(cfg.replace(ivsp_detach_input=detach)).train()
        batch = synthetic_pair_batch(cfg, seed=1)
        losses = compute_losses(model(batch, compute_poses=False), batch, model.config)
        assert {"ivsp", "stat_ivsp_teacher_copy", "stat_rank_in", "stat_rank_out", "stat_cvsi_rel_update"} <= set(losses)
        losses["ivsp"].backward()
        proj_grad = model.cvsi.input_proj.weight.grad
        gate_grad = model.cvsi.blocks_q[0].gate_att.grad
        assert gate_grad is not None and float(gate_grad.abs().max()) > 0
        if detach:
            assert proj_grad is None or float(proj_grad.abs().max()) == 0.0
        else:
            assert proj_grad is not None and float(proj_grad.abs().max()) > 0


def test_configs_written_before_the_fixes_rebuild_the_first_release_model():
    from regtool.models.config import LEGACY_VALUES, ModelConfig

    old = ModelConfig.preset("tiny").to_dict()
    for key in LEGACY_VALUES:
        old.pop(key)
    cfg = ModelConfig.from_dict(old)
    assert cfg.cvsi_gate_init is None and not cfg.cvsi_input_norm and cfg.ragc_frame == "camera"
    assert ModelConfig.from_dict(ModelConfig().to_dict()) == ModelConfig()


def test_resume_check_compares_a_pre_fix_checkpoint_config_at_its_legacy_values():
    from regtool.models.config import LEGACY_VALUES, ModelConfig
    from regtool.train.task import CvsiTask

    saved = ModelConfig.preset("tiny").to_dict()
    for key in LEGACY_VALUES:
        saved.pop(key)
    normalised = CvsiTask.normalised_model_config(saved)
    assert normalised == ModelConfig.preset("tiny").replace(**LEGACY_VALUES).to_dict()
