"""`regtool render`: render a fixed pair set to BOP format + pairs.json (resumable).

    regtool render --out DIR --pairs N --protocol {view-pairs,challenging,first-frame,mild,real-like,real-reference}
                   --seed S [--meshes DIR] [--split val|train] [--objects K] [--width W --height H]
                   [--workers N] [--rgb-format png|jpg]

Pairs are written by a background thread (PNG encoding overlaps rendering); --workers N renders in
N forked processes (by default one per usable core, up to 4, once there are enough pairs to share),
which also encode their pairs' images, so only the files' bytes reach the writing process. Colour is
lossless PNG by default; --rgb-format jpg writes JPEG (quality 95, as BOP's PBR images), about
15% faster on 2 cores (depth and masks stay PNG).
Pair k is a pure function of (seed, protocol, k), so an interrupted run resumes where it stopped
(pairs already in DIR/pairs.json are kept) and a second protocol can be appended to the same DIR.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from regtool.data.pairs import PROTOCOLS

AUTO_PAIRS_PER_WORKER = 8   # the default --workers forks a process only per this many pairs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output directory (BOP layout + pairs.json)")
    parser.add_argument("--pairs", type=int, default=10, help="number of pairs to render")
    parser.add_argument("--protocol", default="view-pairs", choices=sorted(PROTOCOLS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--meshes", default=None,
                        help="folder of PLY/OBJ meshes (a BOP models/ folder in mm is detected) used as targets")
    parser.add_argument("--mesh-units", default="auto", choices=["auto", "m", "mm"])
    parser.add_argument("--split", default="val", choices=["val", "train"],
                        help="procedural object split (val objects are never used in training)")
    parser.add_argument("--objects", type=int, default=10, help="number of distinct target objects")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--random-size", action="store_true", help="draw each image size from 320x240 to 800x600")
    parser.add_argument("--fixed-intrinsics", action="store_true", help="no focal / principal point jitter")
    parser.add_argument("--clean", action="store_true", help="no sensor noise (exact depth, float)")
    parser.add_argument("--rgb-format", default="png", choices=["png", "jpg"],
                        help="colour images as lossless PNG or as JPEG (quality 95, as BOP's PBR images); depth "
                             "and masks are always PNG")
    parser.add_argument("--workers", type=int, default=None,
                        help="render processes, forked (1: render in this process; 0: one per usable core, at most "
                             f"4; default: as 0, but at most one per {AUTO_PAIRS_PER_WORKER} pairs to render, so small "
                             "renders stay in this process); the output does not depend on it (--random-size always "
                             "renders in this process)")


class _PairSink:
    """Writes rendered pairs in a background thread, in submission order, so PNG encoding
    (cv2.imwrite releases the GIL) overlaps the rendering of the next pair.

    Everything that touches the BopWriter runs on that one thread, so the files, image ids and
    JSON are exactly those of writing in the loop. The JSON files (scene_*.json,
    test_targets_bop19.json, pairs.json) are rewritten at most every ``flush_s`` seconds and at
    the end; pairs.json is written last and only lists pairs whose images are on disk, so an
    interrupted run resumes correctly (a pair rendered after the last flush is rendered again)."""

    def __init__(self, writer, data: dict, pairs_path: Path, names: dict, flush_s: float = 2.0,
                 max_pending: int = 2):
        import queue
        import threading

        self.writer, self.data, self.pairs_path, self.names = writer, data, pairs_path, names
        self.flush_s = float(flush_s)
        self.queue = queue.Queue(maxsize=max_pending)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="regtool-render-writer", daemon=True)
        self._thread.start()

    def submit(self, k: int, asset, pair) -> None:
        self._raise()
        self.queue.put((k, asset, pair))
        self._raise()

    def close(self) -> None:
        """Drain the queue, write the JSON files, re-raise a writer error."""
        self.queue.put(None)
        self._thread.join()
        self._raise()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def _flush(self) -> None:
        from regtool.data.bop import _write_json

        self.writer.flush()
        _write_json(self.pairs_path, self.data)

    def _write(self, k: int, asset, pair) -> None:
        from regtool.data.bop_writer import EncodedPair

        names, writer = self.names, self.writer
        if asset.obj_id not in names:
            names[asset.obj_id] = max(names.values(), default=0) + 1
            writer.write_model(names[asset.obj_id], asset)
        obj = names[asset.obj_id]
        im = max((int(i) + 1 for i in writer._scene(obj)["scene_camera"]), default=0)
        store = writer.store_pair if isinstance(pair, EncodedPair) else writer.write_pair
        entry = store(pair, k, obj, query_scene_im=(obj, im), ref_scene_im=(obj, im + 1))
        self.data["pairs"].append(entry)

    def _work(self) -> None:
        import time

        last = time.monotonic()
        dirty = False
        while True:
            item = self.queue.get()
            if item is None:
                break
            if self.error is not None:
                continue  # keep draining so the producer never blocks
            try:
                self._write(*item)
                dirty = True
                if time.monotonic() - last >= self.flush_s:
                    self._flush()
                    last, dirty = time.monotonic(), False
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread
                self.error = exc
        if dirty and self.error is None:
            try:
                self._flush()
            except BaseException as exc:  # noqa: BLE001
                self.error = exc


@dataclass
class _RenderJob:
    """What a render process needs (inherited through fork, never pickled)."""

    protocol: str
    targets: object
    distractors: object
    seed: int
    scene_cfg: object
    sensor_cfg: object
    rgb_format: str = "png"


def _render_one(job: _RenderJob, k: int):
    from regtool.data.pairs import render_pair

    return render_pair(k, job.protocol, job.targets, job.distractors, job.seed, job.scene_cfg,
                       job.sensor_cfg, write_meshes=False)


def _worker_main(job: _RenderJob, ks: list[int], results) -> None:
    """Render process: pairs ``ks`` in order -> results queue of (k, encoded pair, asset or None
    when this worker sent that asset before) or ("error", text). The pairs are encoded here
    (bop.encode_pair), so the files' bytes, not the images, cross to the writing process."""
    import traceback

    from regtool.data import render
    from regtool.data.bop_writer import encode_pair

    # one ray-casting thread per worker: the workers already share the cores (each ray is cast
    # alone, so the results do not depend on it). cv2.setNumThreads is not called here: after a
    # fork it can wait forever on the parent's thread pool.
    render.CAST_THREADS = 1
    sent = set()
    try:
        for k in ks:
            pair = encode_pair(_render_one(job, k), job.rgb_format)
            asset = job.targets[k % len(job.targets)]
            results.put((k, pair, None if asset.obj_id in sent else asset))
            sent.add(asset.obj_id)
    except BaseException:  # noqa: BLE001 - reported to the parent
        results.put(("error", traceback.format_exc()))


def _worker_count(requested: int | None, n_pending: int) -> int:
    """--workers (None: the default) and the number of pairs to render -> render processes."""
    import os

    if requested is not None and requested > 0:
        n = requested
    else:
        try:
            n = min(len(os.sched_getaffinity(0)), 4)
        except AttributeError:  # not Linux
            n = min(os.cpu_count() or 1, 4)
        if requested is None:
            n = min(n, n_pending // AUTO_PAIRS_PER_WORKER)
    return max(1, min(n, n_pending))


def _assign(pending: list[int], n_targets: int, n_workers: int) -> list[int]:
    """Owner worker of each pending pair: by target object when there are enough objects, so
    each worker builds (and detects the symmetries of) only its own objects; else round robin."""
    if n_targets >= 2 * n_workers:
        return [(k % n_targets) % n_workers for k in pending]
    return [i % n_workers for i in range(len(pending))]


def _parallel_pairs(job: _RenderJob, pending: list[int], n_workers: int, max_ahead: int = 3):
    """Start ``n_workers`` forked render processes now; return a generator of (k, pair, asset)
    for ``pending`` in order.

    Pair k is a pure function of (seed, protocol, k), so the pairs are those of a serial run;
    each worker runs at most ``max_ahead`` pairs ahead of the consumer (bounded memory)."""
    import multiprocessing as mp
    import sys

    ctx = mp.get_context("fork")
    owners = _assign(pending, len(job.targets), n_workers)
    queues = [ctx.Queue(maxsize=max_ahead) for _ in range(n_workers)]
    procs = [ctx.Process(target=_worker_main, name=f"regtool-render-{w}", daemon=True,
                         args=(job, [k for k, o in zip(pending, owners) if o == w], queues[w]))
             for w in range(n_workers)]
    for stream in (sys.stdout, sys.stderr):  # else a child flushes a copy of what is buffered
        stream.flush()
    for p in procs:
        p.start()
    return _collect(pending, owners, procs, queues)


def _collect(pending, owners, procs, queues, stall_s: float = 900.0):
    import queue as queue_mod

    assets = {}
    try:
        for k, w in zip(pending, owners):
            waited = 0.0
            while True:
                try:
                    item = queues[w].get(timeout=1.0)
                    break
                except queue_mod.Empty:
                    waited += 1.0
                    if not procs[w].is_alive() and queues[w].empty():
                        raise RuntimeError(f"render worker {w} exited (code {procs[w].exitcode}) before pair {k}")
                    if waited >= stall_s:
                        raise RuntimeError(f"render worker {w}: no pair for {stall_s:.0f} s (stuck?); "
                                           "rerun with --workers 1 (the run resumes)")
            if item[0] == "error":
                raise RuntimeError(f"render worker {w} failed on its pairs:\n{item[1]}")
            if item[0] != k:  # cannot happen: each worker renders its pairs in order
                raise RuntimeError(f"render worker {w}: expected pair {k}, got {item[0]}")
            k, pair, asset = item
            if asset is not None:
                assets[asset.obj_id] = asset
            yield k, pair, assets[pair.obj_name]
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)


MIN_IMAGE_SIDE = 96    # pixels: the smallest --width / --height checked to render every protocol (64 fails)


def _check_args(args: argparse.Namespace) -> None:
    """InputError naming the flag for a count, seed or image size render cannot use."""
    from regtool.errors import InputError

    if args.workers is not None and args.workers < 0:
        raise InputError(f"--workers: expected 0 (one per core), 1 (this process) or more, got {args.workers}")
    for flag, value, low in (("--pairs", args.pairs, 0), ("--objects", args.objects, 1), ("--seed", args.seed, 0),
                             ("--width", args.width, MIN_IMAGE_SIDE), ("--height", args.height, MIN_IMAGE_SIDE)):
        if value < low:
            raise InputError(f"{flag}: expected at least {low}, got {value}")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from regtool.data.bop import PAIRS_FORMAT
    from regtool.data.bop_writer import BopWriter
    from regtool.data.pairs import object_pool
    from regtool.data.scene import SceneConfig
    from regtool.data.sensor import SensorConfig

    _check_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pairs_path = out / "pairs.json"
    data = json.loads(pairs_path.read_text()) if pairs_path.exists() else {"format": PAIRS_FORMAT, "split": "test", "pairs": []}
    done = {p["pair_id"] for p in data["pairs"]}
    if args.meshes:
        from regtool.data.mesh_sources import load_mesh_folder

        targets = load_mesh_folder(args.meshes, units=args.mesh_units)
    else:
        targets = object_pool(args.split, range(args.objects))
    distractors = object_pool(args.split, range(args.objects, args.objects + 8), detect_symmetry=False)
    scene_cfg = SceneConfig(width=args.width, height=args.height, random_image_size=args.random_size,
                            random_intrinsics=not args.fixed_intrinsics)
    sensor_cfg = SensorConfig.clean() if args.clean else SensorConfig()
    writer = BopWriter(out, rgb_format=args.rgb_format)
    names = {v.get("regtool_name"): int(k) for k, v in writer.models_info.items()}
    pending = [k for k in range(args.pairs) if f"{args.protocol}_{args.seed}_{k:06d}" not in done]
    job = _RenderJob(args.protocol, targets, distractors, args.seed, scene_cfg, sensor_cfg, args.rgb_format)
    n_workers = _worker_count(args.workers, len(pending))
    if args.random_size:
        # The sensor's shared noise bank grows with the largest image a process has seen, so with
        # mixed image sizes a pair's noise depends on what its process rendered before: render in
        # one process, in order, to keep the files those of a serial run.
        n_workers = 1
    if n_workers > 1:  # fork the render processes before the writer thread starts
        items = _parallel_pairs(job, pending, n_workers)
    else:
        items = ((k, _render_one(job, k), targets[k % len(targets)]) for k in pending)
    sink = _PairSink(writer, data, pairs_path, names)
    try:
        for k, pair, asset in tqdm(items, total=len(pending), desc=f"render {args.protocol}"):
            sink.submit(k, asset, pair)
    finally:
        if hasattr(items, "close"):
            items.close()  # stops the render processes on an error or interrupt
        sink.close()  # on an interrupt too: what was rendered is written and listed
    print(f"{len(data['pairs'])} pairs in {pairs_path}")
    return 0


def main(argv=None) -> int:  # pragma: no cover - for `python -m regtool.data.cli`
    parser = argparse.ArgumentParser(prog="regtool render")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
