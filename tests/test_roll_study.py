"""examples/roll_study.py: a query rolled by quarter turns is the view of an exactly rolled camera."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from regtool.observation import Observation
from regtool.preprocess import backproject

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "roll_study.py"


def _study():
    spec = importlib.util.spec_from_file_location("roll_study", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("turns", [1, 2, 3])
def test_a_rolled_observation_back_projects_to_the_rolled_points(turns):
    rng = np.random.default_rng(turns)
    H, W = 40, 60
    depth = rng.uniform(0.5, 0.9, (H, W)).astype(np.float32)
    mask = np.zeros((H, W), bool)
    mask[5:30, 10:50] = True
    K = np.array([[80.0, 0, 27.3], [0, 75.0, 18.9], [0, 0, 1]])      # fx != fy, off-centre principal point
    obs = Observation(rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8), depth=depth, K=K, mask=mask, depth_scale=1.0)
    turned, R4 = _study().rolled(obs, turns)
    assert turned.depth.shape == ((W, H) if turns % 2 else (H, W))
    before, _ = backproject(obs.depth.astype(float), obs.K, obs.mask)
    after, _ = backproject(turned.depth.astype(float), turned.K, turned.mask)
    expected = before @ R4[:3, :3].T
    order = lambda p: p[np.lexsort(np.round(p, 9).T)]  # noqa: E731
    np.testing.assert_allclose(order(after), order(expected), atol=1e-9)
    assert np.allclose(R4[:3, :3] @ R4[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(R4[:3, :3]), 1.0)
