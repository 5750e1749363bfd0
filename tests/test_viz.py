import numpy as np
import torch

from regtool.models.cvsi import CVSIBlock
from regtool.viz.attention import block_attention
from regtool.viz.figures import cosine_similarity_map, correspondence_residuals


def test_block_attention_rows_are_distributions_and_reproduce_the_block_update():
    torch.manual_seed(0)
    block = CVSIBlock(dim=16, heads=4, ffn_mult=2, gate_init=0.5).eval()
    with torch.no_grad():
        block.gate_ffn.uniform_(0.2, 0.8)
    x, other = torch.randn(1, 5, 16), torch.randn(1, 7, 16)
    att = block_attention(block, x, other)
    assert att.shape == (1, 4, 5, 7)
    assert torch.allclose(att.sum(-1), torch.ones(1, 4, 5))
    # the gated attention-weighted values + residual + gated FFN equal the block's own forward
    v = block.w_v(block.norm_in(other)).view(1, 7, 4, 4).transpose(1, 2)
    delta = block.gate_att * (att @ v).transpose(1, 2).reshape(1, 5, 16)
    mid = x + delta
    assert torch.allclose(mid + block.gate_ffn * block.ffn(block.norm_ffn(mid)), block(x, other), atol=1e-5)


def test_cosine_similarity_map_of_a_token_to_itself_is_one():
    t = np.random.default_rng(0).normal(size=(6, 3))
    sim = cosine_similarity_map(t, 2)
    assert sim[2] == 1.0 or np.isclose(sim[2], 1.0)
    assert np.all(np.abs(sim) <= 1 + 1e-12)


def test_correspondence_residuals_are_zero_for_the_true_pose():
    from regtool.geometry import make_transform, random_rotation, transform_points

    rng = np.random.default_rng(1)
    T = make_transform(random_rotation(rng), [0.1, 0, 0])
    q = rng.normal(size=(10, 3))
    r = transform_points(T, q)
    corr = np.stack([np.arange(10), np.arange(10)], 1)
    assert np.allclose(correspondence_residuals(q, r, corr, T), 0)
    assert correspondence_residuals(q, r, corr, np.eye(4)).max() > 0


def test_depth_error_figure_shows_a_known_offset_in_millimetres():
    from regtool.viz.figures import depth_error_figure

    measured = np.full((20, 30), 0.800)
    rendered = np.full((20, 30), 0.805)
    rendered[:5] = 0                       # no model there: not part of the error map
    fig = depth_error_figure(measured, rendered)
    err = np.ma.filled(fig.axes[0].images[0].get_array(), np.nan)
    assert np.allclose(err[5:], 5.0) and np.isnan(err[:5]).all()
