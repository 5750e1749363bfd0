"""Rendering throughput (not a test): ``python -m regtool.data.benchmark [--pairs N] [--width W --height H]``.

Reports pairs per second for (1) pairs rendered from scratch (two new scenes per pair, sensor
effects, Observations), with and without clutter, and (2) pairs drawn from per-object view caches
(render once, pair many: only sensor effects and mask perturbations per pair), and the cost of
filling a cache. Objects are generated before timing (their cost is reported separately).
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args(argv)

    from regtool.data.pairs import PROTOCOLS, Protocol, make_pair, object_pool, render_pair
    from regtool.data.scene import SceneConfig
    from regtool.data.sensor import SensorConfig
    from regtool.data.view_cache import ObjectViewCache

    cfg = SceneConfig(width=args.width, height=args.height)
    t = time.perf_counter()
    targets = object_pool("val", range(5))
    distractors = object_pool("val", range(5, 13), detect_symmetry=False)
    _ = [targets[i] for i in range(len(targets))] + [distractors[i] for i in range(len(distractors))]
    print(f"object generation: {(time.perf_counter() - t) / 13:.3f} s/object (5 with symmetry detection, 8 without)")

    for label, proto in (("no clutter", Protocol("view-pairs", n_distractors=(0, 0))),
                         ("clutter 2-4", Protocol("view-pairs", n_distractors=(2, 4), touching_prob=0.9))):
        render_pair(0, proto, targets, distractors, 0, cfg, write_meshes=False)  # warm-up
        t, c = time.perf_counter(), time.process_time()
        for k in range(args.pairs):
            render_pair(k, proto, targets, distractors, 0, cfg, write_meshes=False)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        print(f"from scratch, {label}: {args.pairs / dt:.1f} pairs/s wall, {args.pairs / dc:.1f} pairs per "
              f"CPU-second ({args.width}x{args.height})")

    for label, nd in (("no clutter", (0, 0)), ("clutter 2-4", (2, 4))):
        t = time.perf_counter()
        cache = ObjectViewCache.render(targets[0], 18, 0, distractors,
                                       SceneConfig(width=args.width, height=args.height, n_distractors=nd))
        fill = time.perf_counter() - t
        rng = np.random.default_rng(0)
        n = 4 * args.pairs
        t, c = time.perf_counter(), time.process_time()
        for k in range(n):
            proto = PROTOCOLS["challenging" if k % 3 == 0 else "view-pairs"]
            i, j, _ = cache.draw(rng, proto.angle_range)
            make_pair(str(k), cache.asset, cache.views[i], cache.views[j], proto, rng, SensorConfig(),
                      symmetries=cache.symmetries, model_points=cache.model_points)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        print(f"view cache, {label}: fill {fill / 18:.3f} s/view; draws {n / dt:.1f} pairs/s wall, "
              f"{n / dc:.1f} per CPU-second "
              f"(crops around the target, sensor noise + mask perturbation per pair)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
