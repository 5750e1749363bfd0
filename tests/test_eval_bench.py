"""The benchmark runner: scoring, isolation from ground truth, failures, resume, shards, report.

Pairs are built here (a rendered box seen from two poses) and the methods are small test
backends registered through the registry, so these tests need neither the data module nor the
real backends. Run as a script (``python -m tests.test_eval_bench --out DIR --mesh PATH``) it is
one torchrun-style rank of the two-process test.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import regtool
from regtool.data.pairs import Pair
from regtool.backends.registry import Backend, BackendOutput, register_backend
from regtool.eval import bench
from regtool.eval.bench import BenchSpec
from regtool.geometry.se3 import invert_transform
from regtool.result import RegistrationResult

REPO = Path(__file__).resolve().parents[1]
W, H = 160, 120
K = np.array([[160.0, 0.0, 80.0], [0.0, 160.0, 60.0], [0.0, 0.0, 1.0]])
BOX = (0.08, 0.05, 0.03)
ROTATIONS_DEG = [4.0, 12.0, 25.0, 38.0, 55.0, 80.0]
EXPLODE_MARKER = 13          # a query whose pixel (0, 0) is this value makes "test_flaky" raise





@register_backend("test_centroid")
class CentroidBackend(Backend):
    """Identity rotation, centres aligned: right for small rotations, wrong for large ones."""

    def estimate(self, query, ref, seed):
        T = np.eye(4)
        T[:3, 3] = ref.points.mean(0) - query.points.mean(0)
        ratio = min(len(query.points), len(ref.points)) / max(len(query.points), len(ref.points))
        return BackendOutput(T, query.points[:0], ref.points[:0], np.zeros((0, 2), np.int64),
                             confidence=float(ratio), timings={"match": 0.0})


@register_backend("test_flaky")
class FlakyBackend(CentroidBackend):
    """Like test_centroid, but raises on marked query images (a pair that breaks a method)."""

    def estimate(self, query, ref, seed):
        if query.rgb is not None and query.rgb[0, 0, 0] == EXPLODE_MARKER:
            raise RuntimeError("marked pair")
        return super().estimate(query, ref, seed)


def box_mesh():
    from regtool._o3d import o3d

    mesh = o3d.geometry.TriangleMesh.create_box(*BOX)
    mesh.translate(-np.asarray(BOX) / 2)
    return mesh


def write_box_mesh(path: Path) -> str:
    from regtool._o3d import o3d

    o3d.io.write_triangle_mesh(str(path), box_mesh())
    return str(path)


def observation(mesh, T, marker=False):
    from regtool.data.render import render_depth

    depth = render_depth(mesh, T, K, W, H).astype(np.float64)
    rgb = np.full((H, W, 3), 128, np.uint8)
    rgb[depth > 0] = (200, 80, 40)
    if marker:
        rgb[0, 0] = EXPLODE_MARKER
    return regtool.Observation(rgb=rgb, depth=depth, K=K, mask=depth > 0, depth_scale=1.0)


def make_pairs(mesh_path: str | None, n: int = len(ROTATIONS_DEG), marked=(2,)) -> list[Pair]:
    rng = np.random.default_rng(0)
    mesh = box_mesh()
    # Model points on the box surface: uniform in the box, one coordinate pushed onto a face.
    pts = rng.uniform(-1, 1, (400, 3))
    pts[np.arange(400), rng.integers(0, 3, 400)] = rng.choice([-1.0, 1.0], 400)
    pts *= np.asarray(BOX) / 2
    pairs = []
    for i, angle in enumerate(ROTATIONS_DEG[:n]):
        T_q = np.eye(4)
        T_q[:3, :3] = Rotation.from_euler("xyz", [20, -30, 10 * i], degrees=True).as_matrix()
        T_q[:3, 3] = [0.0, 0.0, 0.45]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T_r = T_q.copy()
        T_r[:3, :3] = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix() @ T_q[:3, :3]
        pairs.append(Pair(
            pair_id=f"box-{i:03d}", query=observation(mesh, T_q, marker=i in marked),
            ref=observation(mesh, T_r), T_query_m2c=T_q, T_ref_m2c=T_r, obj_id="box",
            model_points=pts, diameter=float(np.linalg.norm(BOX)), symmetries=np.eye(4)[None],
            mesh_path=mesh_path, protocol="near" if angle < 30 else "far", rotation_deg=angle))
    return pairs


@pytest.fixture(scope="module")
def mesh_path(tmp_path_factory):
    return write_box_mesh(tmp_path_factory.mktemp("mesh") / "box.ply")


@pytest.fixture(scope="module")
def pairs(mesh_path):
    return make_pairs(mesh_path)


SPEC = BenchSpec(methods=["test_centroid", "test_flaky"], data="test boxes", gallery_size=3)


@pytest.fixture(scope="module")
def single_run(pairs, tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    bench.run_bench(pairs, SPEC, out, progress=False)
    return out


def _accuracy_view(out: Path):
    """The report's content that must not depend on how the work was split (no timings)."""
    summary = json.loads((out / "summary.json").read_text())
    per_pair = json.loads((out / "per_pair_errors.json").read_text())
    for r in per_pair:
        r.pop("seconds")
        r.pop("timings")
    table = [line.rsplit(",", 1)[0] for line in (out / "results.csv").read_text().splitlines()]
    return summary["accuracy"], per_pair, table         # the table without its time column


def test_a_perfect_relative_pose_scores_zero_error(pairs, tmp_path, monkeypatch):
    truth = {id(p.query): p.T_ref_from_query for p in pairs}

    def oracle(query, ref, method, refine=None, seed=0):
        return RegistrationResult(transformation=truth[id(query)], method=method, confidence=1.0,
                                  timings={"total": 0.0})

    monkeypatch.setattr(regtool, "register", oracle)
    bench.run_bench(pairs[:3], BenchSpec(methods=["oracle"]), tmp_path, progress=False)
    records, _ = bench.load_records(tmp_path)
    assert len(records) == 3
    for r in records:
        assert r["errors"]["mssd"] == pytest.approx(0.0, abs=1e-9)
        assert r["errors"]["mspd"] == pytest.approx(0.0, abs=1e-6)
        assert max(r["errors"]["vsd"]) == 0.0
    acc = json.loads((tmp_path / "summary.json").read_text())["accuracy"]["oracle"]["all"]
    assert acc["AR"] == 1.0 and acc["AR_includes_VSD"]


def test_register_sees_only_the_two_observations_and_the_run_settings(pairs, tmp_path, monkeypatch):
    calls = []
    real_register = regtool.register

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return real_register(*args, **kwargs)

    monkeypatch.setattr(regtool, "register", spy)
    spec = BenchSpec(methods=["test_centroid"], refine=None, seed=7)
    bench.run_shard(pairs[:2], spec, tmp_path, progress=False)
    assert len(calls) == 3                      # one warm-up + two pairs
    for (args, kwargs), pair in zip(calls, [pairs[0]] + pairs[:2]):
        assert args[0] is pair.query and args[1] is pair.ref and len(args) == 2
        assert kwargs == {"method": "test_centroid", "refine": None, "seed": 7}


def test_centroid_method_succeeds_on_small_and_fails_on_large_rotations(single_run):
    records, _ = bench.load_records(single_run)
    centroid = {r["rotation_deg"]: r for r in records if r["method"] == "test_centroid"}
    assert bench.is_success(centroid[4.0])
    assert not bench.is_success(centroid[80.0])
    # Rotation error of a rotation-free estimate is the relative rotation itself.
    assert centroid[80.0]["errors"]["re_deg"] == pytest.approx(80.0, abs=1e-6)


def test_a_pair_that_raises_is_recorded_and_the_run_goes_on(single_run):
    records, _ = bench.load_records(single_run)
    flaky = [r for r in records if r["method"] == "test_flaky"]
    assert len(flaky) == len(ROTATIONS_DEG)
    broken = [r for r in flaky if r["status"] == "error"]
    assert [r["pair_id"] for r in broken] == ["box-002"]
    assert "RuntimeError: marked pair" in broken[0]["error"]
    summary = json.loads((single_run / "summary.json").read_text())["accuracy"]
    # The raising pair counts as wrong: flaky's AR is below centroid's by exactly that pair's share.
    centroid_records = [r for r in records if r["method"] == "test_centroid" and r["pair_id"] != "box-002"]
    from regtool.eval.report import accuracy_stats

    expected = accuracy_stats(centroid_records)["AR"] * (len(ROTATIONS_DEG) - 1) / len(ROTATIONS_DEG)
    assert summary["test_flaky"]["all"]["AR"] == pytest.approx(expected)
    assert "box-002 / test_flaky: RuntimeError: marked pair" in (single_run / "report.md").read_text()


def test_report_has_table_plots_gallery_and_machine(single_run):
    report = (single_run / "report.md").read_text()
    assert "AR per protocol (AR_BOP)" in report
    header = (single_run / "results.csv").read_text().splitlines()
    assert header[0] == "Method,AR far (%),AR near (%),Mean (%),\"Time (s, median)\""
    assert len(header) == 3
    for name in ("rotation_bins.png", "reliability.png", "gallery/test_centroid.png", "details.csv"):
        assert (single_run / name).stat().st_size > 0
    assert bench.describe_machine()["cpu"] in report
    bins = json.loads((single_run / "summary.json").read_text())["accuracy"]["test_centroid"]["rotation_bins"]
    assert [b["lo_deg"] for b in bins] == [0.0, 10.0, 20.0, 30.0, 50.0, 80.0]


def test_resume_runs_only_the_missing_pairs(pairs, tmp_path, monkeypatch):
    spec = BenchSpec(methods=["test_centroid"])
    jsonl = bench.run_shard(pairs[:4], spec, tmp_path, progress=False)
    lines = jsonl.read_text().splitlines()
    jsonl.write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])     # killed while writing line 3
    calls = []
    real_register = regtool.register
    monkeypatch.setattr(regtool, "register", lambda *a, **k: calls.append(a) or real_register(*a, **k))
    bench.run_shard(pairs[:4], spec, tmp_path, progress=False)
    expected = [pairs[2].query, pairs[2].query, pairs[3].query]     # warm-up, then the two missing
    assert len(calls) == 3 and all(c[0] is q for c, q in zip(calls, expected))
    assert sorted(r["pair_id"] for r in bench.read_jsonl(jsonl)) == [p.pair_id for p in pairs[:4]]


def test_resume_refuses_an_output_directory_of_other_settings(pairs, tmp_path):
    bench.run_shard(pairs[:1], BenchSpec(methods=["test_centroid"]), tmp_path, progress=False)
    with pytest.raises(regtool.InputError, match="--out"):
        bench.run_shard(pairs[:1], BenchSpec(methods=["test_centroid"], seed=3), tmp_path, progress=False)


def test_shards_merge_to_the_single_process_report(pairs, single_run, tmp_path):
    for k in (1, 0):
        bench.run_shard(pairs, SPEC, tmp_path, shard=(k, 2), progress=False)
    bench.merge(tmp_path)
    assert _accuracy_view(tmp_path) == _accuracy_view(single_run)
    assert sorted(p.name for p in (tmp_path / "gallery").glob("*.png")) == \
        sorted(p.name for p in (single_run / "gallery").glob("*.png"))


def test_two_ranks_as_processes_merge_on_rank_zero(mesh_path, single_run, tmp_path):
    procs = []
    for rank in (0, 1):
        env = dict(os.environ, RANK=str(rank), WORLD_SIZE="2", OMP_NUM_THREADS="1")
        env.pop("MASTER_ADDR", None)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "tests.test_eval_bench", "--out", str(tmp_path), "--mesh", mesh_path],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    outputs = [p.communicate(timeout=240)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert _accuracy_view(tmp_path) == _accuracy_view(single_run)


@pytest.mark.slow
def test_torchrun_ranks_meet_at_a_gloo_barrier_and_rank_zero_merges(mesh_path, single_run, tmp_path):
    import shutil

    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    if not Path(torchrun).exists():
        pytest.skip("torchrun is not installed")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(
        [torchrun, "--standalone", "--nproc-per-node", "2", "-m", "tests.test_eval_bench",
         "--out", str(tmp_path), "--mesh", mesh_path],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert _accuracy_view(tmp_path) == _accuracy_view(single_run)


def test_without_meshes_vsd_is_skipped_and_the_report_says_so(tmp_path):
    pairs = make_pairs(None, n=2, marked=())
    bench.run_bench(pairs, BenchSpec(methods=["test_centroid"]), tmp_path, progress=False)
    acc = json.loads((tmp_path / "summary.json").read_text())["accuracy"]["test_centroid"]["all"]
    assert acc["AR_VSD"] is None and not acc["AR_includes_VSD"]
    assert acc["AR"] == pytest.approx((acc["AR_MSSD"] + acc["AR_MSPD"]) / 2)
    assert "VSD was skipped" in (tmp_path / "report.md").read_text()


def test_parse_shard_accepts_k_of_n_and_rejects_the_rest():
    assert bench.parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "-1/2", "a/b", "3"):
        with pytest.raises(regtool.InputError, match="--shard"):
            bench.parse_shard(bad)


def _rank_main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--mesh", required=True)
    args = parser.parse_args()
    bench.run_bench(make_pairs(args.mesh), SPEC, args.out, progress=False)


if __name__ == "__main__":
    _rank_main()


@register_backend("test_seed_offset")
class SeedOffsetBackend(CentroidBackend):
    """test_centroid moved by ``seed`` cm along x: each method seed scores differently."""

    def estimate(self, query, ref, seed):
        out = super().estimate(query, ref, seed)
        out.transformation[0, 3] += 0.01 * seed
        return out


def test_method_seeds_repeat_each_method_on_the_same_pairs_and_report_mean_and_spread(pairs, tmp_path, monkeypatch):
    from regtool.eval.seeds import parse_seeds, run_seeds

    seen = []
    real_register = regtool.register

    def spy(query, ref, **kwargs):
        seen.append((id(query), kwargs["seed"]))
        return real_register(query, ref, **kwargs)

    monkeypatch.setattr(regtool, "register", spy)
    run_seeds(pairs[:3], BenchSpec(methods=["test_seed_offset"], seed=5), tmp_path, [0, 2], progress=False)
    per_seed = [json.loads((tmp_path / f"seed_{s}" / "summary.json").read_text())["accuracy"]["test_seed_offset"]
                ["all"]["AR"] for s in (0, 2)]
    row = json.loads((tmp_path / "seeds.json").read_text())["methods"]["test_seed_offset"]
    assert row["AR"] == pytest.approx(per_seed) and per_seed[0] > per_seed[1]   # 2 cm off scores lower
    assert row["mean"] == pytest.approx(np.mean(per_seed)) and row["spread"] == pytest.approx(per_seed[0] - per_seed[1])
    assert {s for _, s in seen} == {0, 2}
    assert {q for q, s in seen if s == 0} == {q for q, s in seen if s == 2}      # the same pairs
    assert "| test_seed_offset |" in (tmp_path / "seeds.md").read_text()
    assert parse_seeds("0,1,2") == [0, 1, 2]
    with pytest.raises(regtool.InputError, match="--seeds"):
        parse_seeds("0,0")
