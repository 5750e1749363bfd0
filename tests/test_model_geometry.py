"""Geometry of the CVSI model: weighted SVD, pose hypotheses, invariant embeddings and frames."""
import numpy as np
import pytest
import torch

from regtool.geometry.frames import global_reference_frame, knn_indices, lrf_neighbourhood, to_frame
from regtool.geometry.kabsch import weighted_svd_torch
from regtool.geometry.se3 import make_transform, random_rotation, rotation_error_deg
from regtool.models.geo_transformer import GeometricStructureEmbedding, all_pairs_index
from regtool.models.matcher import coarse_pose, fine_pose, transform
from tests._model_fixtures import asymmetric_cloud


def _rigid(rng, max_deg=None):
    return torch.tensor(make_transform(random_rotation(rng, max_deg), rng.uniform(-0.2, 0.2, 3)), dtype=torch.float64)


def test_weighted_svd_recovers_pose_exactly_and_ignores_zero_weight_pairs():
    rng = np.random.default_rng(0)
    T = _rigid(rng)
    src = torch.tensor(rng.normal(size=(2, 40, 3)))
    tgt = transform(T, src)
    tgt[:, :10] += torch.tensor(rng.normal(size=(2, 10, 3)))       # corrupted pairs ...
    w = torch.tensor(rng.uniform(0.5, 2.0, (2, 40)))
    w[:, :10] = 0.0                                                  # ... carry no weight
    est = weighted_svd_torch(src, tgt, w)
    assert torch.allclose(est, T.expand(2, 4, 4), atol=1e-9)


def test_hypothesis_stage_recovers_pose_with_half_the_matches_wrong():
    rng = np.random.default_rng(1)
    N = 80
    pts_q = torch.tensor(asymmetric_cloud(N, rng))[None]
    T = _rigid(rng)
    perm = torch.tensor(rng.permutation(N))
    pts_r = transform(T, pts_q)[:, perm]                             # ref point k = moved query perm[k]
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(N)                                      # query i sits at ref index inv[i]
    match = inv.clone()
    wrong = torch.tensor(rng.choice(N, N // 2, replace=False))
    match[wrong] = torch.tensor(rng.integers(0, N, N // 2))          # 50% outliers (random ref points)
    scores = torch.zeros(1, N, N, dtype=torch.float64)
    scores[0, torch.arange(N), match] = 1.0
    out = coarse_pose(scores, pts_q, pts_r, torch.tensor([0.005]), n_triplets=500, n_keep=100, seed=0)
    assert rotation_error_deg(out["T"][0].numpy(), T.numpy()) < 1e-3
    assert torch.allclose(out["T"][0, :3, 3], T[:3, 3], atol=1e-6)
    assert 0.45 <= float(out["confidence"][0]) <= 0.6               # about half are inliers


def test_fine_pose_recovers_residual_motion_from_soft_scores():
    rng = np.random.default_rng(2)
    N = 60
    pts_r = torch.tensor(asymmetric_cloud(N, rng))[None]
    T_delta = _rigid(rng, max_deg=5.0)
    T_delta[:3, 3] = 0.003
    pts_q = transform(torch.linalg.inv(T_delta), pts_r)            # aligned query = ref moved back
    scores = torch.full((1, N, N), 0.01, dtype=torch.float64) + torch.eye(N, dtype=torch.float64)[None]
    out = fine_pose(scores, pts_q, pts_r, torch.tensor([0.01]), iters=2)
    assert torch.allclose(out["T_delta"][0], T_delta, atol=1e-8)


def test_geometric_embedding_is_invariant_to_a_rigid_motion():
    rng = np.random.default_rng(3)
    pts = torch.tensor(asymmetric_cloud(50, rng), dtype=torch.float64)[None] * 10
    moved = transform(_rigid(rng), pts)
    emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a_deg=15.0, angle_k=3).double()
    for pair_idx in (all_pairs_index(1, 50, "cpu"), knn_indices(pts, 8)):
        e0, e1 = emb(pts, pair_idx), emb(moved, pair_idx)
        assert e0.shape == (1, 50, pair_idx.shape[-1], 16)
        assert torch.allclose(e0, e1, atol=1e-6)
    # and it does see the geometry: a non-rigid stretch changes it
    stretched = pts * torch.tensor([1.5, 1.0, 1.0], dtype=torch.float64)
    assert not torch.allclose(emb(pts, knn_indices(pts, 8)), emb(stretched, knn_indices(pts, 8)), atol=1e-3)


def test_grf_coordinates_and_lrf_features_are_invariant_to_a_rigid_motion():
    rng = np.random.default_rng(4)
    pts = torch.tensor(asymmetric_cloud(200, rng), dtype=torch.float64)[None]
    T = _rigid(rng)
    moved = transform(T, pts)
    g0 = to_frame(pts, *global_reference_frame(pts))
    g1 = to_frame(moved, *global_reference_frame(moved))
    assert torch.allclose(g0, g1, atol=1e-8)
    assert abs(float(g0.norm(dim=-1).max()) - 1.0) < 1e-9            # radius 1 in GRF units
    c, axes, r = global_reference_frame(moved)
    assert torch.allclose(axes[0] @ axes[0].T, torch.eye(3, dtype=torch.float64), atol=1e-9)
    assert float(torch.det(axes[0])) > 0
    idx = knn_indices(pts, 9)[:, :, 1:]
    one = torch.ones(1, dtype=torch.float64)
    assert torch.allclose(lrf_neighbourhood(pts, idx, one), lrf_neighbourhood(moved, idx, one), atol=1e-7)


def test_tabulated_embedding_equals_the_direct_sinusoid_formula():
    from regtool.models.geo_transformer import sinusoidal_embedding

    torch.manual_seed(0)
    rng = np.random.default_rng(5)
    pts = torch.tensor(asymmetric_cloud(30, rng) * 15, dtype=torch.float64)[None]   # radius ~1
    emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a_deg=15.0, angle_k=2).double()
    idx = all_pairs_index(1, 30, "cpu")
    v = pts[:, None, :, :] - pts[:, :, None, :]                                       # (1, N, N, 3)
    direct = emb.proj_d(sinusoidal_embedding(v.norm(dim=-1) / 0.2, 16))
    anchors = knn_indices(pts, 3)[0, :, 1:]
    v_x = (pts[0, anchors] - pts[0, :, None])[None]                                   # (1, N, 2, 3)
    angle = torch.atan2(torch.linalg.cross(v_x[:, :, None].expand(-1, -1, 30, -1, -1),
                                           v[:, :, :, None].expand(-1, -1, -1, 2, -1)).norm(dim=-1),
                        (v_x[:, :, None] * v[:, :, :, None]).sum(-1))
    direct = (direct + emb.proj_a(sinusoidal_embedding(angle / np.radians(15.0), 16)).amax(dim=3)).detach()
    got = emb(pts, idx).detach()
    assert torch.allclose(got, direct, atol=2e-3 * float(direct.abs().max()))


def _pose_about_z(deg: float, shift: float) -> torch.Tensor:
    a = np.deg2rad(deg)
    T = torch.eye(4, dtype=torch.float64)
    T[:2, :2] = torch.tensor([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    T[0, 3] = shift
    return T


def test_distinct_hypotheses_skips_near_duplicates_and_repeats_when_short():
    from regtool.models.matcher import distinct_hypotheses

    # scores best first: 0 (0 deg), 1 (3 deg: a duplicate of 0), 2 (40 deg), 3 (0 deg, 5 cm away), 4 (1 deg, 1 mm)
    T = torch.stack([_pose_about_z(0, 0), _pose_about_z(3, 0), _pose_about_z(40, 0),
                     _pose_about_z(0, 0.05), _pose_about_z(1, 0.001)])[None]
    score = torch.tensor([[0.9, 0.8, 0.7, 0.6, 0.5]])
    assert distinct_hypotheses(T, score, 3, torch.tensor([0.01])).tolist() == [[0, 2, 3]]
    assert distinct_hypotheses(T, score, 5, torch.tensor([0.01])).tolist() == [[0, 2, 3, 3, 3]]
    assert distinct_hypotheses(T, score, 1, torch.tensor([0.01])).tolist() == [[0]]


def test_distinct_hypotheses_is_the_greedy_suppression_pose_by_pose():
    from scipy.spatial.transform import Rotation

    from regtool.models.matcher import distinct_hypotheses

    def greedy(T, score, k, min_shift):      # the definition, one candidate at a time
        chosen = []
        for h in np.argsort(-score, kind="stable"):
            angles = [np.degrees(Rotation.from_matrix(T[c, :3, :3].T @ T[h, :3, :3]).magnitude()) for c in chosen]
            shifts = [np.linalg.norm(T[c, :3, 3] - T[h, :3, 3]) for c in chosen]
            if all(a > 10.0 or s > min_shift for a, s in zip(angles, shifts)) and len(chosen) < k:
                chosen.append(int(h))
        return chosen + [chosen[-1]] * (k - len(chosen))

    rng = np.random.default_rng(5)
    for trial in range(20):
        H = 60                               # clusters of near-duplicates around a few poses
        centres = Rotation.random(4, random_state=trial).as_matrix()
        R = Rotation.from_matrix(centres[rng.integers(0, 4, H)]) * Rotation.from_rotvec(rng.normal(0, 0.08, (H, 3)))
        T = np.tile(np.eye(4), (H, 1, 1))
        T[:, :3, :3] = R.as_matrix()
        T[:, :3, 3] = rng.normal(0, 0.02, (H, 3))
        score = rng.random(H)
        got = distinct_hypotheses(torch.from_numpy(T)[None].float(), torch.from_numpy(score)[None].float(), 8,
                                  torch.tensor([0.03]))
        assert got[0].tolist() == greedy(T.astype(np.float32).astype(float), score.astype(np.float32), 8, 0.03)


def test_coarse_candidates_start_with_the_pose_and_each_is_refitted_on_its_inliers():
    """Half the matches follow T, the other half a second rigid motion T2: the two best distinct
    candidates recover T and T2 exactly (each refitted on its own inliers), best score first."""
    rng = np.random.default_rng(3)
    N = 80
    pts_q = torch.tensor(asymmetric_cloud(N, rng))[None]
    T, T2 = _rigid(rng), _rigid(rng)
    first = torch.arange(N) < 48                                      # 60% follow T, 40% follow T2
    pts_r = torch.where(first[:, None], transform(T, pts_q[0]), transform(T2, pts_q[0]))[None]
    scores = torch.eye(N, dtype=torch.float64)[None]                  # query i <-> ref i
    out = coarse_pose(scores, pts_q, pts_r, torch.tensor([0.002]), n_triplets=800, n_keep=400, seed=0,
                      n_candidates=2)
    cands = out["candidates"][0]
    assert torch.equal(cands[0], out["T"][0])
    assert torch.allclose(cands[0], T, atol=1e-8) and torch.allclose(cands[1], T2, atol=1e-8)
    assert out["candidate_scores"][0].tolist() == pytest.approx([0.6, 0.4])
    assert out["candidate_inliers"][0, 0].tolist() == first.tolist()
