"""`regtool render`: render a fixed pair set to BOP format + pairs.json (resumable).

    regtool render --out DIR --pairs N --protocol {view-pairs,challenging,first-frame,mild}
                   --seed S [--meshes DIR] [--split val|train] [--objects K] [--width W --height H]

Pair k is a pure function of (seed, protocol, k), so an interrupted run resumes where it stopped
(pairs already in DIR/pairs.json are kept) and a second protocol can be appended to the same DIR.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from regtool.data.pairs import PROTOCOLS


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
        names, writer = self.names, self.writer
        if asset.obj_id not in names:
            names[asset.obj_id] = max(names.values(), default=0) + 1
            writer.write_model(names[asset.obj_id], asset)
        obj = names[asset.obj_id]
        im = max((int(i) + 1 for i in writer._scene(obj)["scene_camera"]), default=0)
        entry = writer.write_pair(pair, k, obj, query_scene_im=(obj, im), ref_scene_im=(obj, im + 1))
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


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from regtool.data.bop import BopWriter, PAIRS_FORMAT
    from regtool.data.pairs import object_pool, render_pair
    from regtool.data.scene import SceneConfig
    from regtool.data.sensor import SensorConfig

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
    writer = BopWriter(out)
    names = {v.get("regtool_name"): int(k) for k, v in writer.models_info.items()}
    sink = _PairSink(writer, data, pairs_path, names)
    try:
        for k in tqdm(range(args.pairs), desc=f"render {args.protocol}"):
            pair_id = f"{args.protocol}_{args.seed}_{k:06d}"
            if pair_id in done:
                continue
            asset = targets[k % len(targets)]
            pair = render_pair(k, args.protocol, targets, distractors, args.seed, scene_cfg, sensor_cfg,
                               write_meshes=False)
            sink.submit(k, asset, pair)
    finally:
        sink.close()  # on an interrupt too: what was rendered is written and listed
    print(f"{len(data['pairs'])} pairs in {pairs_path}")
    return 0


def main(argv=None) -> int:  # pragma: no cover - for `python -m regtool.data.cli`
    parser = argparse.ArgumentParser(prog="regtool render")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
