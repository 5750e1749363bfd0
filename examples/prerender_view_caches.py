"""Render the per-object view caches a training config reads (``data.source=view-cache``) before
training, so that runs started side by side do not render the same objects twice.

    python examples/prerender_view_caches.py --cache cache/views [--config default] [--part 0/2]

``--part i/n`` renders every n-th object starting at i (run n of them in parallel). The caches
are the ones ``regtool train`` would render on first use (same objects, seeds and scene).
"""
from __future__ import annotations

import argparse

from tqdm import tqdm

from regtool.data.dataset import RenderedPairDataset
from regtool.train.config import load_config
from regtool.train.data_source import _scene_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, help="the data.view_cache_dir of the runs")
    parser.add_argument("--config", default="default")
    parser.add_argument("--part", default="0/1", help="i/n: every n-th object from i")
    args = parser.parse_args()
    part, n_parts = (int(v) for v in args.part.split("/"))
    data = load_config(args.config, [f"data.view_cache_dir={args.cache}"]).data
    dataset = RenderedPairDataset(split="train", n_objects=data.n_train_objects, length=1,
                                  protocols=dict(data.protocol_mix), seed=data.seed, cache_dir=data.view_cache_dir,
                                  scene_cfg=_scene_config(data), n_distractor_objects=data.n_distractor_objects,
                                  memory_cache=1)
    for k in tqdm(range(part, data.n_train_objects, n_parts), desc=f"view caches {args.part}"):
        dataset.view_cache(k)


if __name__ == "__main__":
    main()
