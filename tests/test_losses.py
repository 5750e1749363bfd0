"""Training losses on hand-made cases: InfoNCE with dustbin, WBCE, IVSP, RAGC, targets."""
import math

import numpy as np
import pytest
import torch

from regtool.geometry.se3 import make_transform, random_rotation
from regtool.losses import (
    infonce_matching_loss,
    ivsp_affinity_loss,
    ivsp_view_loss,
    match_targets,
    overlap_wbce_loss,
    rac_normalisation,
    ragc_loss,
    ragc_targets,
    symmetric_relative_poses,
    visible_at_pixels,
)


def test_infonce_matches_a_hand_computed_cross_entropy_with_dustbin():
    # 1 query point + dustbin row, 2 ref points + dustbin column
    logits = torch.tensor([[[2.0, 0.0, 1.0],
                            [0.5, 3.0, 0.0]]])
    target_q = torch.tensor([[0]])          # query 0 <-> ref 0
    target_r = torch.tensor([[0, 1]])       # ref 0 <-> query 0, ref 1 -> dustbin (index Nq = 1)
    row = -math.log(math.exp(2) / (math.exp(2) + 1 + math.exp(1)))
    col0 = -math.log(math.exp(2) / (math.exp(2) + math.exp(0.5)))
    col1 = -math.log(math.exp(3) / (math.exp(0) + math.exp(3)))
    expected = 0.5 * (row + 0.5 * (col0 + col1))
    assert float(infonce_matching_loss(logits, target_q, target_r)) == pytest.approx(expected, rel=1e-6)


def test_wbce_weighs_positives_and_negatives_equally():
    logit = torch.tensor([[2.0, -1.0, -1.0, -1.0]])
    label = torch.tensor([[True, False, False, False]])
    # one positive (weight 0.5 * 4 / 1 = 2), three negatives (weight 0.5 * 4 / 3 each)
    bce_pos = -math.log(1 / (1 + math.exp(-2.0)))
    bce_neg = -math.log(1 - 1 / (1 + math.exp(1.0)))
    expected = (2 * bce_pos + 3 * (2 / 3) * bce_neg) / 4
    got = overlap_wbce_loss(logit, logit, label, label)
    assert float(got) == pytest.approx(expected, rel=1e-6)


def test_ivsp_on_three_tokens_matches_hand_value_and_gradient():
    teacher = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]], requires_grad=True)
    student = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]], requires_grad=True)
    c = 1 / math.sqrt(2)
    a_d = torch.tensor([[1, 0, c], [0, 1, c], [c, c, 1]])
    a_d_c = a_d - a_d.mean()
    a_s = torch.tensor([[1.0, 1, 0], [1, 1, 0], [0, 0, 1]])            # max(cos, 0)
    loss = ivsp_view_loss(teacher, student, form="paper")
    assert float(loss.detach()) == pytest.approx(float(-(a_d_c * a_s).mean()), abs=1e-6)
    # linear in A_S: dL/dA_S = -A_D_centred / M^2, and no gradient reaches the teacher affinity
    a_s_leaf = a_s.clone()[None].requires_grad_(True)
    a_d_leaf = a_d.clone()[None].requires_grad_(True)
    ivsp_affinity_loss(a_d_leaf, a_s_leaf, form="paper").backward()
    assert torch.allclose(a_s_leaf.grad[0], -a_d_c / 9)
    assert a_d_leaf.grad is None
    loss.backward()
    assert teacher.grad is None or torch.count_nonzero(teacher.grad) == 0   # teacher detached
    assert student.grad is not None


def test_paper_ivsp_is_not_minimal_at_a_copy_of_the_teacher():
    torch.manual_seed(0)
    teacher = torch.randn(1, 6, 4)
    copy = teacher.clone().requires_grad_(True)
    loss = ivsp_view_loss(teacher, copy, form="paper")
    loss.backward()
    assert copy.grad.abs().max() > 1e-4                                 # still a descent direction


def test_rac_normalisation_is_exact_and_reference_targets_are_within_0_91():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * [0.05, 0.03, 0.01] + [0.1, 0.0, 0.7]
    centre, scale = rac_normalisation(pts)
    w = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1)).max()
    assert scale == pytest.approx(1 / (1.1 * w))
    assert np.allclose(centre, pts.mean(0))
    T = torch.tensor(make_transform(random_rotation(rng), [0.1, 0.2, 0.0]), dtype=torch.float64)[None]
    p_r = torch.tensor(pts)[None]
    p_q = (p_r - T[:, :3, 3]) @ T[0, :3, :3]                           # query = ref moved back by T
    u_q, u_r = ragc_targets(p_q, p_r, T, torch.tensor(centre)[None], torch.tensor([scale]))
    assert float(u_r.norm(dim=-1).max()) <= 1 / 1.1 + 1e-9
    assert torch.allclose(u_q, u_r, atol=1e-9)                          # aligned query = reference coords


def test_ragc_loss_is_smooth_l1_with_stated_beta_over_object_points_only():
    pred = torch.zeros(1, 2, 3)
    target = torch.tensor([[[0.02, 0.0, 0.0], [0.5, 0.0, 0.0]]])
    mask = torch.tensor([[True, False]])                                 # second point: not object
    beta = 0.05
    expected_q = 0.5 * 0.02 ** 2 / beta
    got = ragc_loss(pred, pred, target, target, mask, mask, beta=beta)
    assert float(got) == pytest.approx(expected_q, rel=1e-6)


def test_match_targets_use_nearest_neighbour_radius_and_visible_mask():
    pts_r = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]])
    T = torch.eye(4)[None]
    T[0, 0, 3] = 0.5                                                     # query x + 0.5 = ref x
    pts_q = torch.tensor([[[-0.45, 0, 0], [0.6, 0, 0], [5.0, 0, 0]]])  # -> 0.05, 1.1, 5.5
    visible = torch.tensor([[True, False, True]])
    tq, tr = match_targets(pts_q, pts_r, T, torch.tensor([0.2]), visible)
    assert tq.tolist() == [[0, 3, 3]]          # 2nd: not visible -> dustbin, 3rd: too far
    assert tr.tolist() == [[0, 3, 3]]          # ref 1's nearest visible query is too far


def test_symmetric_relative_poses_start_with_the_ground_truth():
    rng = np.random.default_rng(1)
    Tq = make_transform(random_rotation(rng), [0, 0, 0.6])
    Tr = make_transform(random_rotation(rng), [0, 0.1, 0.7])
    flip = make_transform(np.diag([-1.0, -1.0, 1.0]), [0, 0, 0])
    sym = symmetric_relative_poses(Tr, Tq, np.stack([np.eye(4), flip]))
    assert sym.shape == (2, 4, 4)
    assert np.allclose(sym[0], Tr @ np.linalg.inv(Tq))
    assert np.allclose(sym[1], Tr @ flip @ np.linalg.inv(Tq))


def test_visible_at_pixels_reads_the_mask_at_rounded_pixels():
    mask = np.zeros((4, 5), bool)
    mask[1, 2] = True
    assert visible_at_pixels(np.array([[2.2, 0.9], [0, 0], [10, 10]]), mask).tolist() == [True, False, False]


def test_mse_ivsp_matches_hand_value_and_is_minimal_at_the_teacher():
    from regtool.losses.ivsp import teacher_copy_value

    teacher = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    student = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    c = 1 / math.sqrt(2)
    a_d = torch.tensor([[1, 0, c], [0, 1, c], [c, c, 1]])
    a_s = torch.tensor([[1.0, 1, 0], [1, 1, 0], [0, 0, 1]])
    assert float(ivsp_view_loss(teacher, student, form="mse")) == pytest.approx(float(((a_s - a_d) ** 2).mean()), abs=1e-6)
    copy = teacher.clone().requires_grad_(True)
    loss = ivsp_view_loss(teacher, copy, form="mse")
    loss.backward()
    assert float(loss.detach()) == pytest.approx(0.0, abs=1e-7)
    assert float(copy.grad.abs().max()) < 1e-6                           # a stationary point
    assert float(teacher_copy_value(teacher, form="mse")) == pytest.approx(0.0, abs=1e-7)
    assert float(teacher_copy_value(teacher, form="paper")) < 0.0


def test_foreground_ivsp_ignores_background_tokens_and_centres_over_foreground_pairs():
    torch.manual_seed(1)
    teacher, student = torch.randn(1, 5, 4), torch.randn(1, 5, 3)
    fg = torch.tensor([[True, True, True, False, False]])
    for form in ("mse", "paper"):
        loss = ivsp_view_loss(teacher, student, fg, form)
        # changing background tokens (teacher or student) changes nothing
        t2, s2 = teacher.clone(), student.clone()
        t2[:, 3:], s2[:, 3:] = torch.randn(1, 2, 4), torch.randn(1, 2, 3)
        assert float(ivsp_view_loss(t2, s2, fg, form)) == pytest.approx(float(loss), abs=1e-6)
        # and it equals the loss over the three foreground tokens alone
        assert float(ivsp_view_loss(teacher[:, :3], student[:, :3], None, form)) == pytest.approx(float(loss), abs=1e-6)


def test_effective_rank_of_hand_made_token_sets():
    from regtool.losses.ivsp import effective_rank

    t = torch.linspace(-1, 1, 20)
    line = torch.stack([t, 2 * t, torch.zeros(20)], dim=1)[None]            # one direction
    assert float(effective_rank(line)) == pytest.approx(1.0, abs=1e-4)
    square = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])[None]   # two equal ones
    assert float(effective_rank(square)) == pytest.approx(2.0, abs=1e-4)
    fg = torch.tensor([[True, True, False, False]])                          # only the x pair: rank 1
    assert float(effective_rank(square, fg)) == pytest.approx(1.0, abs=1e-4)


def test_grf_ragc_targets_do_not_depend_on_the_reference_camera_orientation():
    """Moving the whole scene rigidly (another reference camera) leaves the GRF-frame targets
    unchanged; the camera-frame targets rotate with it."""
    from regtool.geometry.frames import global_reference_frame

    rng = np.random.default_rng(3)
    p_r = torch.tensor(rng.normal(size=(1, 80, 3)) * [0.06, 0.03, 0.015] + [0.0, 0.0, 0.6])
    T = torch.tensor(make_transform(random_rotation(rng), [0.05, -0.02, 0.1]))[None]
    p_q = (p_r - T[:, :3, 3]) @ T[0, :3, :3]
    M = torch.tensor(make_transform(random_rotation(rng), [0.1, 0.0, 0.2]))    # new reference camera
    p_r2 = p_r @ M[:3, :3].T + M[:3, 3]
    T2 = M[None] @ T

    def targets(pr, Tr, axes_on):
        centre, scale = rac_normalisation(pr[0].numpy())
        axes = global_reference_frame(pr)[1] if axes_on else None
        return ragc_targets(p_q, pr, Tr, torch.tensor(centre)[None], torch.tensor([scale]), axes)

    uq1, ur1 = targets(p_r, T, True)
    uq2, ur2 = targets(p_r2, T2, True)
    assert torch.allclose(ur1, ur2, atol=1e-9) and torch.allclose(uq1, uq2, atol=1e-9)
    assert torch.allclose(uq1, ur1, atol=1e-9)                              # aligned query = reference
    cq1, _ = targets(p_r, T, False)
    cq2, _ = targets(p_r2, T2, False)
    assert not torch.allclose(cq1, cq2, atol=1e-3)
