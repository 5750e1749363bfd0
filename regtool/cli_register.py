"""``regtool register`` and ``regtool methods``."""
from __future__ import annotations

import argparse
import dataclasses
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
        parser.add_argument(f"--{view}-depth-scale", type=float, default=None,
                            help=f"METRES per {view} depth unit (default: --depth-scale)")
    parser.add_argument("--depth-scale", type=float, default=None,
                        help="METRES per depth unit of both views (0.001 for mm PNGs); "
                             "default from each camera.json, else 0.001 (1.0 for float depth)")
    parser.add_argument("--method", default="cvsi",
                        help="a method of `regtool methods`, or several separated by commas "
                             "(each proposes a pose, the verifier picks)")
    parser.add_argument("--options", default=None,
                        help='backend options as JSON per method, as `regtool bench` takes them, '
                             'e.g. \'{"cvsi": {"pool": null}}\'')
    parser.add_argument("--weights", default=None,
                        help="cvsi weights: a shipped name (b0, full) or a checkpoint path")
    parser.add_argument("--device", default=None, help="where the model runs: cpu, cuda or cuda:N")
    parser.add_argument("--refine", default=None,
                        choices=["icp", "point_to_point", "point_to_plane", "colored_icp", "gicp"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="result.json", help="JSON result path")
    parser.add_argument("--viz", default=None, help="write an overlay PNG of the reference mask on the query")


def parse_method_options(text: str | None, names: list[str], flag: str = "--options",
                         methods_flag: str = "--method") -> dict:
    """``{"method": {"option": value}}`` JSON -> {name: dict of options} for every name of
    ``names`` (an empty dict for a method the JSON leaves out). An InputError for invalid JSON,
    another shape, or a method that is not among ``names`` (the methods ``methods_flag`` runs).
    ``regtool register`` and ``regtool bench`` both parse their ``--options`` here."""
    options = {name: {} for name in names}
    if not text:
        return options
    try:
        given = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{flag}: not valid JSON ({exc})") from exc
    if not isinstance(given, dict) or not all(isinstance(v, dict) for v in given.values()):
        raise InputError(f'{flag}: expected {{"method": {{"option": value}}}}, got {text!r}')
    unknown = sorted(set(given) - set(names))
    if unknown:
        raise InputError(f"{flag}: options for {unknown}, which {methods_flag} does not run ({names})")
    for name, opts in given.items():
        options[name].update(opts)
    return options


def _add_shorthand(options: dict, field: str, value) -> None:
    """--weights / --device: the backend option ``field`` of every method whose Options has it
    (of the one method, even without it: its backend then names the unknown option)."""
    from regtool.backends.registry import get_backend_class

    if value is None:
        return
    takers = [name for name in options
              if field in {f.name for f in dataclasses.fields(get_backend_class(name).Options)}]
    if not takers and len(options) > 1:
        raise InputError(f"--{field}: none of the methods {list(options)} takes {field!r}")
    for name in takers or list(options):
        options[name].setdefault(field, value)


def run_register(args) -> int:
    import regtool

    names = [m.strip() for m in args.method.split(",") if m.strip()]
    if not names:
        raise InputError("--method: expected a method name or several separated by commas")
    options = parse_method_options(args.options, names)
    _add_shorthand(options, "weights", args.weights)
    _add_shorthand(options, "device", args.device)
    views = {}
    for view in ("query", "ref"):
        scale = getattr(args, f"{view}_depth_scale")
        views[view] = regtool.Observation.from_files(
            rgb=getattr(args, f"{view}_rgb"), depth=getattr(args, f"{view}_depth"),
            mask=getattr(args, f"{view}_mask"), K=_parse_K(getattr(args, f"{view}_K")),
            depth_scale=args.depth_scale if scale is None else scale)
    # one method: its options as keywords; several: {method: {option: value}}, as register takes them
    method, kwargs = (names[0], options[names[0]]) if len(names) == 1 else (names, options)
    res = regtool.register(views["query"], views["ref"], method=method, refine=args.refine, seed=args.seed,
                           **kwargs)
    Path(args.out).write_text(json.dumps(res.to_dict(), indent=2))
    print(json.dumps({k: res.to_dict()[k] for k in ("method", "fitness", "confidence")}))
    print(f"wrote {args.out}")
    if args.viz:
        from regtool.viz.overlay import transferred_mask_overlay

        transferred_mask_overlay(views["query"], views["ref"], res.transformation, args.viz)
        print(f"wrote {args.viz}")
    return 0
