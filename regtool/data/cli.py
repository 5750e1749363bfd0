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


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from regtool.data.bop import BopWriter, PAIRS_FORMAT, _write_json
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
    for k in tqdm(range(args.pairs), desc=f"render {args.protocol}"):
        pair_id = f"{args.protocol}_{args.seed}_{k:06d}"
        if pair_id in done:
            continue
        asset = targets[k % len(targets)]
        if asset.obj_id not in names:
            names[asset.obj_id] = max(names.values(), default=0) + 1
            writer.write_model(names[asset.obj_id], asset)
        pair = render_pair(k, args.protocol, targets, distractors, args.seed, scene_cfg, sensor_cfg,
                           write_meshes=False)
        obj = names[asset.obj_id]
        im = max((int(i) + 1 for i in writer._scene(obj)["scene_camera"]), default=0)
        entry = writer.write_pair(pair, k, obj, query_scene_im=(obj, im), ref_scene_im=(obj, im + 1))
        data["pairs"].append(entry)
        writer.flush()
        _write_json(pairs_path, data)
    print(f"{len(data['pairs'])} pairs in {pairs_path}")
    return 0


def main(argv=None) -> int:  # pragma: no cover - for `python -m regtool.data.cli`
    parser = argparse.ArgumentParser(prog="regtool render")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
