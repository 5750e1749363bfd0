"""How much a pose's competitors agree with it: confidence terms of a pick among candidates.

A selection has already maximised the verifier's terms, so a wrong pick scores like a right one on
its own terms. What tells them apart is the rest of the candidate set: a right pose is usually
found by several hypotheses and sources (the learned candidates, vfm_fpfh, ppf), while a wrong
pick often wins narrowly against a very different pose. For a pick among K candidates with
selection scores s (higher = better, comparable within the set, e.g. the listwise scorer's
logits), with d_k the mean displacement of the query's points between the pick's pose and
candidate k, relative to the reference extent:

  mode_mass   softmax(s) mass of the candidates with d_k < ``NEAR_REL`` (the pick included):
              the share of the selection's belief on the pick's pose (1: no rival)
  margin      s_pick - max s_k over the candidates with d_k >= NEAR_REL, capped at ``MARGIN_CAP``
              (the cap when every candidate agrees)
  sources     fraction of the independent sources (the best of each source) that agree with the
              pick (d < NEAR_REL); numbered candidates ("learned_3") are their backend's

Everything is a function of the candidates and their scores: no ground truth.
"""
from __future__ import annotations

import numpy as np

from regtool.geometry.sampling import even_indices

NEAR_REL = 0.1            # poses closer than this x the reference extent count as the same pose
MARGIN_CAP = 10.0
SAMPLE_POINTS = 200       # query points that measure pose displacement
CONSENSUS_TERMS = ("mode_mass", "margin", "sources")


def pose_displacement(poses: np.ndarray, T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """poses (K, 4, 4), T (4, 4), points (N, 3) (the frame the poses map from, metres) ->
    (K,) mean |T_k x - T x| over the points, metres."""
    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    a = points @ T[:3, :3].T + T[:3, 3]
    b = np.einsum("kij,nj->kni", poses[:, :3, :3], points) + poses[:, None, :3, 3]
    return np.linalg.norm(b - a[None], axis=2).mean(axis=1)


def source_of(name: str) -> str:
    """Candidate name -> its source: a numbered candidate of a backend that gives several
    ("learned_3", "support_turns_2") -> the backend ("learned", "support_turns"); a backend name
    is its own source."""
    stem, _, number = name.rpartition("_")
    return stem if stem and number.isdigit() else name


def consensus_terms(poses, scores, pick: int, points, extent: float, names=None) -> dict:
    """poses (K, 4, 4) T_ref_from_query candidates; scores (K,) selection scores (finite: leave out
    candidates not in the competition); pick: index of the returned one; points (N, 3) query points
    (query camera, metres); extent: the reference extent (m); names: K candidate names (None:
    each candidate is its own source) -> {mode_mass, margin, sources} floats (module docstring)."""
    poses = np.asarray(poses, float).reshape(-1, 4, 4)
    scores = np.asarray(scores, float).reshape(-1)
    points = np.asarray(points, float).reshape(-1, 3)
    points = points[even_indices(len(points), SAMPLE_POINTS)]
    near = pose_displacement(poses, poses[pick], points) < NEAR_REL * float(extent)
    near[pick] = True
    weights = np.exp(scores - scores[pick])
    mode_mass = float(weights[near].sum() / weights.sum())
    margin = float(min(scores[pick] - scores[~near].max(), MARGIN_CAP)) if (~near).any() else MARGIN_CAP
    names = [str(k) for k in range(len(poses))] if names is None else [source_of(n) for n in names]
    best_of_source = {}
    for k, src in enumerate(names):
        if src not in best_of_source or scores[k] > scores[best_of_source[src]]:
            best_of_source[src] = k
    sources = float(np.mean([near[k] for k in best_of_source.values()]))
    return {"mode_mass": mode_mass, "margin": margin, "sources": sources}
