"""RegistrationResult: ONE result type for every backend (Open3D's meaning of each field)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RegistrationResult:
    """transformation (4, 4) float64 maps QUERY camera-frame points into the REFERENCE camera
    frame (``P_ref = P_query @ R.T + t``); fitness in [0, 1] (inlier fraction of query points);
    inlier_rmse metres; correspondences (K, 2) int64 indices into query_points / ref_points,
    both (N, 3) float64 metres; confidence in [0, 1]: the verifier's calibrated probability that
    the pose is right (MSSD < 0.1 x diameter; the backend's own score for point-cloud input);
    timings seconds per stage ("total" included); info backend details (``info["failure"]`` says
    why when it failed; ``info["verification"]`` the verifier's terms of the returned pose);
    object_pose (4, 4) float64 metres: the query's object-to-camera pose in a reference set's
    object frame (None unless registered against a ``ReferenceSet``: ``prepare_reference(refs,
    poses=...)``; ``info["reference_index"]`` then names the reference ``transformation`` is
    relative to)."""

    transformation: np.ndarray
    method: str
    fitness: float = 0.0
    inlier_rmse: float = 0.0
    correspondences: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    query_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ref_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    confidence: float = 0.0
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    object_pose: np.ndarray | None = None

    @property
    def failed(self) -> bool:
        return "failure" in self.info

    def to_dict(self) -> dict:
        """JSON-serialisable summary (without the point arrays)."""
        info = {k: v for k, v in self.info.items() if _is_plain(v)}
        return {"method": self.method, "transformation": self.transformation.tolist(),
                "fitness": float(self.fitness), "inlier_rmse": float(self.inlier_rmse),
                "confidence": float(self.confidence), "num_correspondences": int(len(self.correspondences)),
                "timings": {k: float(v) for k, v in self.timings.items()}, "info": info,
                "object_pose": None if self.object_pose is None else np.asarray(self.object_pose).tolist()}


def _is_plain(value) -> bool:
    """JSON-ready scalars, lists, and dicts of them (e.g. info["verification"])."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and _is_plain(v) for k, v in value.items())
    return isinstance(value, (str, int, float, bool, list, type(None)))
