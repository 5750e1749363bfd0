"""CVSI blocks: shared vs separate cross-attention, on/off switch, IVSP-ready outputs."""
import torch

from regtool.models.cvsi import CVSI


def _tokens(seed, B=2, M=10, C=24):
    return torch.randn(B, M, C, generator=torch.Generator().manual_seed(seed))


def test_shared_cvsi_applies_the_same_module_both_ways():
    torch.manual_seed(0)
    cvsi = CVSI(24, 16, blocks=2, heads=4, ffn_mult=2, shared=True)
    assert all(a is b for a, b in zip(cvsi.blocks_q, cvsi.blocks_r))
    a, b = _tokens(1), _tokens(2)
    out_a, out_b = cvsi(a, b)
    swap_b, swap_a = cvsi(b, a)
    assert torch.allclose(out_a, swap_a, atol=1e-6) and torch.allclose(out_b, swap_b, atol=1e-6)


def test_separate_cvsi_has_one_module_per_direction():
    torch.manual_seed(0)
    shared = CVSI(24, 16, blocks=2, heads=4, ffn_mult=2, shared=True)
    separate = CVSI(24, 16, blocks=2, heads=4, ffn_mult=2, shared=False)
    assert all(a is not b for a, b in zip(separate.blocks_q, separate.blocks_r))
    n_block = sum(p.numel() for p in shared.blocks_q.parameters())
    assert sum(p.numel() for p in separate.parameters()) == sum(p.numel() for p in shared.parameters()) + n_block
    a, b = _tokens(1), _tokens(2)
    out_a, _ = separate(a, b)
    _, swap_a = separate(b, a)
    assert not torch.allclose(out_a, swap_a, atol=1e-4)


def test_cvsi_output_depends_on_the_other_view_and_off_switch_only_projects():
    torch.manual_seed(0)
    cvsi = CVSI(24, 16, blocks=1, heads=4, ffn_mult=2)
    a = _tokens(1)
    assert not torch.allclose(cvsi(a, _tokens(2))[0], cvsi(a, _tokens(3))[0], atol=1e-4)
    off = CVSI(24, 16, blocks=3, heads=4, ffn_mult=2, enabled=False)
    assert len(off.blocks_q) == 0
    assert torch.allclose(off(a, _tokens(2))[0], off.input_proj(a))
