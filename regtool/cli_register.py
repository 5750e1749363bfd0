"""``regtool register`` and ``regtool methods``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from regtool.errors import InputError


def add_methods_arguments(parser: argparse.ArgumentParser) -> None:
    pass


def run_methods(args) -> int:
    import regtool

    for name in regtool.methods():
        print(name)
    return 0


def _parse_K(text: str):
    path = Path(text)
    if path.suffix == ".json" or path.exists():
        return text
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError as exc:
        raise InputError(f"K: expected 'fx,fy,cx,cy', 9 numbers or a camera.json path, got {text!r}") from exc
    return np.array(values)


def add_register_arguments(parser: argparse.ArgumentParser) -> None:
    for view in ("query", "ref"):
        parser.add_argument(f"--{view}-rgb", help=f"{view} RGB image (PNG/JPG)")
        parser.add_argument(f"--{view}-depth", required=True, help=f"{view} depth (PNG/EXR/NPY)")
        parser.add_argument(f"--{view}-mask", help=f"{view} object mask (PNG, non-zero = object)")
        parser.add_argument(f"--{view}-K", required=True,
                            help=f"{view} intrinsics: 'fx,fy,cx,cy', 9 numbers or a camera.json")
    parser.add_argument("--depth-scale", type=float, default=None,
                        help="METRES per depth unit (0.001 for mm PNGs); default from camera.json or 0.001")
    parser.add_argument("--method", default="cvsi")
    parser.add_argument("--refine", default=None,
                        choices=["icp", "point_to_point", "point_to_plane", "colored_icp", "gicp"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="result.json", help="JSON result path")
    parser.add_argument("--viz", default=None, help="write an overlay PNG of the reference mask on the query")


def run_register(args) -> int:
    import regtool

    views = {}
    for view in ("query", "ref"):
        views[view] = regtool.Observation.from_files(
            rgb=getattr(args, f"{view}_rgb"), depth=getattr(args, f"{view}_depth"),
            mask=getattr(args, f"{view}_mask"), K=_parse_K(getattr(args, f"{view}_K")),
            depth_scale=args.depth_scale)
    res = regtool.register(views["query"], views["ref"], method=args.method, refine=args.refine, seed=args.seed)
    Path(args.out).write_text(json.dumps(res.to_dict(), indent=2))
    print(json.dumps({k: res.to_dict()[k] for k in ("method", "fitness", "confidence")}))
    print(f"wrote {args.out}")
    if args.viz:
        from regtool.viz.overlay import transferred_mask_overlay

        transferred_mask_overlay(views["query"], views["ref"], res.transformation, args.viz)
        print(f"wrote {args.viz}")
    return 0
