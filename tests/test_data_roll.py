"""regtool.data.roll: a view turned by quarter turns is the view of an exactly rolled camera, and a
pair with its query rolled keeps its ground truth."""
import numpy as np
import pytest

from regtool.data.roll import roll_observation, roll_query
from regtool.observation import Observation
from regtool.preprocess import backproject


def _observation(rng, H=40, W=60):
    depth = rng.uniform(0.5, 0.9, (H, W)).astype(np.float32)
    mask = np.zeros((H, W), bool)
    mask[5:30, 10:50] = True
    K = np.array([[80.0, 0, 27.3], [0, 75.0, 18.9], [0, 0, 1]])      # fx != fy, off-centre principal point
    return Observation(rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8), depth=depth, K=K, mask=mask,
                       depth_scale=1.0)


def _sorted(points):
    return points[np.lexsort(np.round(points, 9).T)]


@pytest.mark.parametrize("turns", [1, 2, 3, 5])
def test_a_rolled_observation_back_projects_to_the_rolled_points(turns):
    obs = _observation(np.random.default_rng(turns))
    rolled, R4 = roll_observation(obs, turns)
    assert rolled.depth.shape == ((60, 40) if turns % 2 else (40, 60))
    before, _ = backproject(obs.depth.astype(float), obs.K, obs.mask)
    after, _ = backproject(rolled.depth.astype(float), rolled.K, rolled.mask)
    np.testing.assert_allclose(_sorted(after), _sorted(before @ R4[:3, :3].T), atol=1e-9)
    R = R4[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.isclose(np.degrees(np.arccos((np.trace(R) - 1) / 2)), [0, 90, 180, 90][turns % 4])


def test_a_pair_with_its_query_rolled_keeps_its_relative_ground_truth():
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    obs = _observation(rng)
    T_q = np.eye(4)
    T_q[:3, 3] = [0.01, -0.02, 0.7]
    pair = SimpleNamespace(query=obs, ref=obs, T_query_m2c=T_q, T_ref_m2c=T_q.copy(), symmetries=np.eye(4)[None],
                           query_visib_mask=obs.mask, rotation_deg=0.0, meta={})
    rolled = roll_query(pair, 1)
    # a model point seen at pixel (u, v) in the query is seen where the rolled camera projects it
    p_model = np.array([0.003, 0.004, 0.01, 1.0])
    project = lambda K, T: (K @ (T @ p_model)[:3])[:2] / (T @ p_model)[2]  # noqa: E731
    u, v = project(obs.K, T_q)
    u2, v2 = project(rolled.query.K, rolled.T_query_m2c)
    assert np.allclose([u2, v2], [v, 60 - 1 - u])
    assert rolled.rotation_deg == pytest.approx(90.0) and rolled.meta["query_roll_deg"] == 90
    assert rolled.query_visib_mask.shape == (60, 40) and pair.T_query_m2c is T_q      # the original untouched


def test_the_training_source_rolls_a_share_of_queries_reproducibly(monkeypatch):
    from regtool.train import data_source
    from regtool.train.config import load_config

    rng = np.random.default_rng(3)
    obs = _observation(rng)
    T = np.eye(4)
    T[2, 3] = 0.7
    from types import SimpleNamespace

    shared = SimpleNamespace(query=obs, ref=obs, T_query_m2c=T, T_ref_m2c=T.copy(), symmetries=np.eye(4)[None],
                             query_visib_mask=None, rotation_deg=0.0, meta={})
    monkeypatch.setattr(data_source, "_pair_source", lambda c: ((lambda position, attempt: shared), True, 1))
    cfg = load_config("tiny", ["data.query_roll=0.5"]).data
    draw = data_source.training_pair_source(cfg)[0]
    rolls = [draw(i, 0).meta.get("query_roll_deg", 0) for i in range(200)]
    assert rolls == [draw(i, 0).meta.get("query_roll_deg", 0) for i in range(200)]      # seeded by position
    assert 0.35 < np.mean([r > 0 for r in rolls]) < 0.65 and set(rolls) == {0, 90, 180, 270}
    assert shared.query is obs and shared.meta == {}                                   # the shared pair untouched
    with pytest.raises(Exception, match="query_roll"):
        load_config("tiny", ["data.query_roll=1.5"])
