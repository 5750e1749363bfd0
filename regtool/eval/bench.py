"""Benchmark runner: every method on the same pairs, per-pair errors appended to JSONL shards.

Layout of an output directory::

    OUT/shards/shard-K-of-N.jsonl       one JSON record per (pair, method), appended as it finishes
    OUT/shards/shard-K-of-N.meta.json   the run spec, the machine, and "finished" when complete
    OUT/gallery/candidates/METHOD/*.png failure overlays drawn by the shard that owned the pair
    OUT/report.md, results.csv, ...     written by ``merge`` (see ``regtool.eval.report``)

The shard K of N owns the pairs ``pairs[K::N]``. Records are keyed by (pair_id, method), so an
interrupted shard resumes where it stopped and ``merge`` of any set of shards gives the same report
as one process over all pairs. ``register`` only ever sees ``pair.query`` and ``pair.ref``: the
ground truth is used after it returns, to score the estimate.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from regtool.errors import InputError
from regtool.eval import metrics
from regtool.eval.records import (  # noqa: F401  (re-exported)
    CANDIDATE_DIR, SUCCESS_MSSD_FRACTION, gallery_candidates, gallery_rank, is_success)
from regtool.eval.shards import (  # noqa: F401  (re-exported)
    SHARD_DIR, distributed_barrier, parse_shard, read_jsonl, repair_jsonl, shard_from_env, shard_paths,
    wait_for_shards)
from regtool.geometry.se3 import invert_transform


@dataclass
class BenchSpec:
    """What a run evaluates. Every shard of one report must share it.

    Attributes:
        methods: the method names, in the report's order
        data: the pairs' source as ``regtool bench --data`` names it (the report's title)
        n_pairs: the first N pairs only (a protocol renders N); None: the source's default
        refine: a regtool.refine method applied after every method; None: none
        seed: the seed of the pair sampling and, unless method_seed is given, of every method
        gallery_size: failure overlays per method
        options: method name -> keyword options of that method (``register(..., **options)``)
        method_seed: the methods' seed; None: ``seed`` (pairs and methods alike)
    """

    methods: list[str]
    data: str = "pairs"
    n_pairs: int | None = None
    refine: str | None = None
    seed: int = 0
    gallery_size: int = 8
    options: dict = field(default_factory=dict)
    method_seed: int | None = None

    @property
    def register_seed(self) -> int:
        return self.seed if self.method_seed is None else int(self.method_seed)

    def identity(self) -> dict:
        d = asdict(self)
        d.pop("gallery_size")
        if d["method_seed"] is None:   # reports written before the field existed stay resumable
            d.pop("method_seed")
        return d


def record_key(pair_id: str, method: str) -> str:
    return f"{pair_id}|{method}"


# ------------------------------------------------------------------------------ machine
def describe_machine() -> dict:
    """CPU model, core counts, torch threads and versions: what a timing depends on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    desc = {"hostname": platform.node(), "cpu": cpu, "logical_cores": os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform()}
    try:
        desc["usable_cores"] = len(os.sched_getaffinity(0))
    except AttributeError:
        desc["usable_cores"] = os.cpu_count()
    try:
        import torch

        desc["torch"] = torch.__version__
        desc["torch_threads"] = torch.get_num_threads()
        desc["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        pass
    try:
        from regtool._o3d import o3d

        desc["open3d"] = o3d.__version__
    except ImportError:
        pass
    return desc


# ------------------------------------------------------------------------------ scoring
def group_of(pair) -> str:
    """Table column of a pair: its dataset and protocol when it names a dataset, else the protocol."""
    dataset = getattr(pair, "dataset", None)
    protocol = getattr(pair, "protocol", None) or "pairs"
    return f"{dataset}/{protocol}" if dataset else protocol


class MeshCache:
    """Meshes read once per path (open3d TriangleMesh, metres)."""

    def __init__(self):
        self._meshes: dict[str, object] = {}

    def get(self, path):
        if path is None:
            return None
        path = str(path)
        if path not in self._meshes:
            from regtool._o3d import o3d

            mesh = o3d.io.read_triangle_mesh(path)
            self._meshes[path] = mesh if len(mesh.triangles) else None
        return self._meshes[path]


def _finite_or_none(x):
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def pose_errors(T_est: np.ndarray, pair, mesh=None, depth_gt=None) -> dict:
    """Errors of an estimated (4, 4) query object-to-camera pose (metres) against the pair's GT.

    Returns mssd (m), mspd (px), add, adds, add_s (m; ADD-S when the object is symmetric),
    re_deg (symmetry-aware), te_m, and vsd ((10,) list, one per tau) when a mesh is given, else None.
    """
    T_gt = pair.T_query_m2c
    pts, sym, K = pair.model_points, pair.symmetries, pair.query.K
    symmetric = metrics.is_symmetric(sym)
    add_value = metrics.add(T_est, T_gt, pts)
    adds_value = metrics.adds(T_est, T_gt, pts)
    out = {
        "mssd": metrics.mssd(T_est, T_gt, pts, sym),
        "mspd": metrics.mspd(T_est, T_gt, pts, K, sym),
        "add": add_value,
        "adds": adds_value,
        "add_s": adds_value if symmetric else add_value,
        "re_deg": metrics.rotation_error(T_est, T_gt, sym),
        "te_m": metrics.translation_error(T_est, T_gt),
        "vsd": None,
    }
    out = {k: _finite_or_none(v) for k, v in out.items()}
    if mesh is not None:
        vsd = metrics.vsd(T_est, T_gt, mesh, pair.query.depth_m, K, pair.diameter, depth_gt=depth_gt)
        out["vsd"] = [float(v) for v in vsd]
    return out


def _pair_fields(pair, index: int) -> dict:
    return {
        "pair_index": int(index), "pair_id": str(pair.pair_id), "group": group_of(pair),
        "protocol": getattr(pair, "protocol", None), "obj_id": str(getattr(pair, "obj_id", "")),
        "rotation_deg": _finite_or_none(getattr(pair, "rotation_deg", None)),
        "diameter": float(pair.diameter), "image_width": int(pair.query.width),
        "symmetric": bool(metrics.is_symmetric(pair.symmetries)),
        "has_mesh": getattr(pair, "mesh_path", None) is not None,
        "T_gt": np.asarray(pair.T_query_m2c, dtype=float).tolist(),
    }


def reference_of(pair):
    """What a pair is registered against: its reference Observation, or, for a reference-set pair
    (``pair.meta["references"]``: [(Observation, T_m2c)], ``regtool.data.reference_sets``), the
    ReferenceSet of them with their ground-truth poses (the model frame is the set's frame)."""
    references = (getattr(pair, "meta", None) or {}).get("references")
    if not references:
        return pair.ref
    from regtool.reference import prepare_reference

    return prepare_reference([obs for obs, _ in references], poses=[T for _, T in references])


def evaluate_pair(pair, index: int, method: str, spec: BenchSpec, meshes: MeshCache,
                  gt_depths: dict) -> dict:
    """Register one pair with one method and score it: a JSON-ready record. Never raises."""
    import regtool

    record = _pair_fields(pair, index)
    record.update(method=method, key=record_key(pair.pair_id, method), status="ok", error=None,
                  failure=None, confidence=0.0, fitness=None, inlier_rmse=None,
                  seconds=None, timings={}, T_est=None, errors=None)
    from regtool.eval.peak_memory import peak_rss_during

    try:   # seconds: timings["total"], the pair's time (loading is timings["load"], apart)
        ref = reference_of(pair)
        res, peak = peak_rss_during(lambda: regtool.register(pair.query, ref, method=method, refine=spec.refine,
                                                             seed=spec.register_seed, **spec.options.get(method, {})))
        record["peak_rss_mb"] = peak / 2 ** 20
    except Exception as exc:  # a bad pair is a recorded failure, the run goes on
        record.update(status="error", error=f"{type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc(limit=4))
        return record
    failure = res.info.get("failure")
    total = res.timings.get("total")
    record.update(confidence=float(res.confidence), fitness=float(res.fitness), inlier_rmse=float(res.inlier_rmse),
                  failure=None if failure is None else str(failure),
                  timings={k: float(v) for k, v in res.timings.items()},
                  seconds=None if total is None else float(total))
    try:
        if res.object_pose is not None:       # a reference set: the pose in its (the model's) frame
            T_est = np.asarray(res.object_pose, dtype=float)
            record["reference_index"] = int(res.info["reference_index"])
        else:
            T_est = invert_transform(res.transformation) @ np.asarray(pair.T_ref_m2c, dtype=float)
        record["T_est"] = T_est.tolist()
        mesh = meshes.get(getattr(pair, "mesh_path", None))
        record["has_mesh"] = mesh is not None
        if mesh is not None and pair.pair_id not in gt_depths:
            from regtool.data.render import render_depth

            gt_depths.clear()
            gt_depths[pair.pair_id] = render_depth(mesh, pair.T_query_m2c, pair.query.K,
                                                   pair.query.width, pair.query.height)
        record["errors"] = pose_errors(T_est, pair, mesh, gt_depths.get(pair.pair_id))
    except Exception as exc:
        record.update(status="error", error=f"scoring failed: {type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc(limit=4))
    return record


# ------------------------------------------------------------------------------ running
def _load_pairs(data, n_pairs: int | None, seed: int) -> list:
    """Pairs of ``data``: a sequence of Pairs, a source of ``load_pairs``, or several sources
    separated by commas (their pairs in turn; n_pairs then limits each source)."""
    if not isinstance(data, (str, os.PathLike)):        # already pairs: any indexable sequence
        return data[:n_pairs] if n_pairs else data
    from regtool.data.pairs import load_pairs
    from regtool.data.reference_sets import parse_source, reference_set_pairs

    def load(source):
        K = parse_source(source)
        if K is not None:      # rendered on the fly, as a protocol name is (default 20 pairs)
            return reference_set_pairs(K, 20 if n_pairs is None else int(n_pairs), seed=seed)
        return load_pairs(source, n_pairs=n_pairs, seed=seed)

    if isinstance(data, str) and "," in data:
        return [p for source in data.split(",") if source for p in load(source)]

    return load(data)


def _check_spec(meta_path: Path, spec: BenchSpec, n_total: int):
    if not meta_path.exists():
        return
    old = json.loads(meta_path.read_text())
    if old.get("spec") != spec.identity() or old.get("n_pairs_total") != n_total:
        raise InputError(f"--out: {meta_path.parent.parent} holds a run with other settings "
                         f"({old.get('spec')}); use another --out or --overwrite")


def _write_json(path: Path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _warm_up(pair, method: str, spec: BenchSpec):
    """One untimed registration per method so model loading and first-call costs stay out of timings."""
    import regtool

    try:
        regtool.register(pair.query, pair.ref, method=method, refine=spec.refine, seed=spec.register_seed,
                         **spec.options.get(method, {}))
    except Exception:
        pass


def run_shard(data, spec: BenchSpec, out_dir, shard: tuple[int, int] = (0, 1),
              progress: bool = True, overwrite: bool = False) -> Path:
    """Evaluate shard (K, N) of the pairs in ``data`` (a list of Pairs, a directory or a protocol
    name for ``regtool.data.pairs.load_pairs``); append records to its JSONL; return that path."""
    from tqdm.auto import tqdm

    k, n = shard
    out_dir = Path(out_dir)
    jsonl, meta_path = shard_paths(out_dir, k, n)
    pairs = _load_pairs(data, spec.n_pairs, spec.seed)
    if overwrite:
        for p in (jsonl, meta_path):
            p.unlink(missing_ok=True)
    _check_spec(meta_path, spec, len(pairs))
    meta = {"spec": spec.identity(), "gallery_size": spec.gallery_size, "shard": [k, n],
            "n_pairs_total": len(pairs), "machine": describe_machine(), "started": time.time(),
            "finished": False, "argv": sys.argv}
    _write_json(meta_path, meta)

    # Pairs are fetched by index only when needed, so a lazy sequence never loads the whole set.
    mine = range(k, len(pairs), n)
    repair_jsonl(jsonl)
    done: dict[int, dict[str, str]] = {}
    for r in read_jsonl(jsonl):
        done.setdefault(r["pair_index"], {})[r["method"]] = r["pair_id"]
    todo = [i for i in mine if any(m not in done.get(i, {}) for m in spec.methods)]
    n_runs = len(mine) * len(spec.methods)
    meshes, gt_depths = MeshCache(), {}
    jsonl.parent.mkdir(parents=True, exist_ok=True)
    with open(jsonl, "a") as f, tqdm(total=n_runs, initial=n_runs - sum(
            m not in done.get(i, {}) for i in todo for m in spec.methods),
            desc=f"bench {k}/{n}", unit="run", disable=not progress) as bar:
        for j, i in enumerate(todo):
            pair = pairs[i]
            earlier_ids = set(done.get(i, {}).values())
            if earlier_ids and earlier_ids != {str(pair.pair_id)}:
                raise InputError(f"--out: pair {i} was {sorted(earlier_ids)} in the earlier run and is "
                                 f"{pair.pair_id!r} now; the data changed, use another --out or --overwrite")
            if j == 0:
                for method in spec.methods:
                    _warm_up(pair, method, spec)
            for method in spec.methods:
                if method in done.get(i, {}):
                    continue
                record = evaluate_pair(pair, i, method, spec, meshes, gt_depths)
                f.write(json.dumps(record) + "\n")
                f.flush()
                bar.update(1)
                bar.set_postfix_str(f"{method} {'ok' if is_success(record) else 'fail'}")

    records = read_jsonl(jsonl)
    write_gallery_candidates(records, pairs, spec, out_dir, meshes)
    meta.update(finished=True, ended=time.time(), n_records=len({r["key"] for r in records}))
    _write_json(meta_path, meta)
    return jsonl


def write_gallery_candidates(records: list[dict], pairs, spec: BenchSpec,
                             out_dir: Path, meshes: MeshCache):
    """Overlay PNGs (query image, GT vs estimated contours) for this shard's gallery candidates."""
    from regtool.eval.gallery import write_overlay

    for method in spec.methods:
        for r in gallery_candidates(records, method, spec.gallery_size):
            path = out_dir / CANDIDATE_DIR / method / f"{r['pair_index']:06d}.png"
            pair = pairs[r["pair_index"]]
            try:
                write_overlay(path, pair, np.asarray(r["T_est"]), meshes.get(getattr(pair, "mesh_path", None)))
            except Exception as exc:  # a gallery image is never worth losing the run
                print(f"gallery: could not draw {r['key']}: {exc}", file=sys.stderr)


def run_bench(data, spec: BenchSpec, out_dir, shard: tuple[int, int] | None = None,
              progress: bool = True, overwrite: bool = False) -> Path | None:
    """Run the benchmark; return the report directory when this process wrote the report.

    shard None: under torchrun each rank takes (RANK, WORLD_SIZE) and rank 0 merges after all
    ranks finish; otherwise one process does everything and merges. shard (K, N): that shard only
    (for Slurm arrays; build the report later with ``merge``).
    """
    env_shard = shard_from_env() if shard is None else None
    if shard is not None:
        run_shard(data, spec, out_dir, shard, progress, overwrite)
        return None
    if env_shard is None or env_shard[1] == 1:
        run_shard(data, spec, out_dir, (0, 1), progress, overwrite)
        return merge(out_dir)
    rank, world = env_shard
    run_shard(data, spec, out_dir, (rank, world), progress and rank == 0, overwrite)
    if not distributed_barrier() and rank == 0:
        wait_for_shards(out_dir, world)
    return merge(out_dir) if rank == 0 else None


def load_records(out_dir) -> tuple[list[dict], list[dict]]:
    """All shard records of ``out_dir`` (one per (pair, method), ordered by pair then method as in
    the spec) and the shard metas."""
    shard_dir = Path(out_dir) / SHARD_DIR
    metas = [json.loads(p.read_text()) for p in sorted(shard_dir.glob("shard-*.meta.json"))]
    if not metas:
        raise InputError(f"--out: no shards in {shard_dir}; run `regtool bench` first")
    specs = {json.dumps(m["spec"], sort_keys=True) for m in metas}
    if len(specs) != 1:
        raise InputError(f"--out: the shards in {shard_dir} come from runs with different settings")
    methods = metas[0]["spec"]["methods"]
    by_key = {}
    for path in sorted(shard_dir.glob("shard-*.jsonl")):
        for r in read_jsonl(path):
            by_key[r["key"]] = r
    order = {m: j for j, m in enumerate(methods)}
    records = sorted(by_key.values(), key=lambda r: (r["pair_index"], order.get(r["method"], len(order))))
    return records, metas


def merge(out_dir) -> Path:
    """Build the report of ``out_dir`` from its shards; return ``out_dir``."""
    from regtool.eval.report import write_report

    records, metas = load_records(out_dir)
    write_report(Path(out_dir), records, metas)
    return Path(out_dir)
