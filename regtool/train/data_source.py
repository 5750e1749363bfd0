"""Where training and validation pairs come from (a thin adapter over ``regtool.data.pairs``).

Training (``training_pair_source``): stream sample ``i`` draws its protocol from
``data.protocol_mix`` and its object from the first ``data.n_train_objects`` TRAINING objects,
then renders the pair with ``render_pair`` (deterministic in the seed and index alone), so any
worker, rank or resumed run renders the same pair for the same ``i``. With ``data.pool_size > 0``
the stream cycles over that many distinct pairs (render once, reuse; see ``samples_cache``).
``data.source = "view-cache"`` draws pairs from per-object caches of rendered views instead
(``regtool.data.dataset.RenderedPairDataset``: render once, pair many; on disk in
``data.view_cache_dir`` when given). A ``data.source`` directory written by ``regtool render`` is
read instead (a finite set, held in memory per process).

Validation (``validation_pairs``): ``data.val_pairs_per_protocol`` pairs per protocol of
``data.val_protocols`` from the VALIDATION objects (never used in training).
"""
from __future__ import annotations

import copy
from functools import lru_cache
from pathlib import Path

import numpy as np

from regtool.errors import InputError
from regtool.train.config import DataConfig

ON_THE_FLY = "on-the-fly"
VIEW_CACHE = "view-cache"
ATTEMPT_STRIDE = 16           # render index = position * ATTEMPT_STRIDE + attempt


def _scene_config(cfg: DataConfig):
    from regtool.data.scene import SceneConfig

    return SceneConfig(width=cfg.image_width, height=cfg.image_height)


@lru_cache(maxsize=4)
def _cached_pair_set(path: str) -> list:
    from regtool.data.pairs import load_pairs

    return load_pairs(path)


def _distractor_pool(n_train_objects: int, n_distractors: int) -> list:
    from regtool.data.pairs import object_pool

    # training objects after the target range: never validation objects
    return object_pool("train", range(n_train_objects, n_train_objects + n_distractors))


def _view_cache_source(cfg: DataConfig):
    """Pairs drawn from per-object caches of rendered views (``regtool.data.dataset``)."""
    from regtool.data.dataset import RenderedPairDataset

    length = 100_000
    state = {}

    def draw(position: int, attempt: int):
        if "dataset" not in state:        # built lazily, once per worker process
            state["dataset"] = RenderedPairDataset(
                split="train", n_objects=cfg.n_train_objects, length=length, protocols=dict(cfg.protocol_mix),
                seed=cfg.seed, cache_dir=cfg.view_cache_dir, scene_cfg=_scene_config(cfg),
                n_distractor_objects=cfg.n_distractor_objects)
        dataset = state["dataset"]
        epoch, idx = divmod(position, length)
        dataset.set_epoch(epoch + attempt * 1_000_003)
        return dataset.get_pair(idx)

    return draw, False, None


def training_pair_source(cfg: DataConfig):
    """-> (draw_pair(position, attempt) -> Pair, finite: bool, length or None); with
    ``cfg.camera_colour`` each view's colour goes through its own camera colour draw
    (``regtool.data.camera_colour``), and with ``cfg.query_roll`` = p the query camera is rolled by
    1, 2 or 3 quarter turns with probability p (``regtool.data.roll``), each seeded by (seed,
    position, attempt) alone."""
    draw, finite, length = _pair_source(cfg)
    if not cfg.camera_colour and not cfg.query_roll:
        return draw, finite, length
    from regtool.data.camera_colour import apply_camera_colour
    from regtool.data.roll import roll_query

    def draw_augmented(position: int, attempt: int):
        pair = copy.copy(draw(position, attempt))     # a rendered set's pairs are shared: never change them
        pair.query, pair.ref = copy.copy(pair.query), copy.copy(pair.ref)
        if cfg.camera_colour:
            rng = np.random.default_rng([cfg.seed, 7919, position, attempt])
            for view in (pair.query, pair.ref):
                if view.rgb is not None:
                    view.rgb = apply_camera_colour(view.rgb, rng)
        if cfg.query_roll:
            rng = np.random.default_rng([cfg.seed, 7927, position, attempt])
            if rng.random() < cfg.query_roll:
                pair = roll_query(pair, int(rng.integers(1, 4)))
        return pair

    return draw_augmented, finite, length


def _pair_source(cfg: DataConfig):
    if cfg.source == VIEW_CACHE:
        return _view_cache_source(cfg)
    if cfg.source != ON_THE_FLY:
        path = Path(cfg.source)
        if not path.is_dir():
            raise InputError(f"data.source: expected {ON_THE_FLY!r}, {VIEW_CACHE!r} or a directory written by "
                             f"`regtool render`, got {cfg.source!r}")
        n = len(_cached_pair_set(str(path)))

        def draw_cached(position: int, attempt: int):
            pairs = _cached_pair_set(str(path))
            return pairs[(position + attempt) % len(pairs)]

        return draw_cached, True, n

    from regtool.data.objects import cached_procedural_object, object_seed
    from regtool.data.pairs import get_protocol, render_pair

    names = list(cfg.protocol_mix)
    for name in names:
        get_protocol(name)
    weights = np.array([cfg.protocol_mix[n] for n in names], dtype=np.float64)
    weights /= weights.sum()
    scene_cfg = _scene_config(cfg)
    state = {}

    def draw(position: int, attempt: int):
        if "distractors" not in state:
            state["distractors"] = _distractor_pool(cfg.n_train_objects, cfg.n_distractor_objects)
        rng = np.random.default_rng([cfg.seed, 104729, position, attempt])
        protocol = names[int(rng.choice(len(names), p=weights))]
        target = cached_procedural_object(object_seed("train", int(rng.integers(cfg.n_train_objects))))
        return render_pair(position * ATTEMPT_STRIDE + attempt, protocol, [target], state["distractors"],
                           seed=cfg.seed, scene_cfg=scene_cfg, write_meshes=False)

    if cfg.pool_size > 0:
        return (lambda position, attempt: draw(position % cfg.pool_size, attempt)), False, None
    return draw, False, None


def validation_pairs(cfg: DataConfig) -> list:
    """Pairs of unseen (validation) objects, ``val_pairs_per_protocol`` per protocol."""
    from regtool.data.pairs import generate_pairs

    pairs = []
    for protocol in cfg.val_protocols:
        pairs.extend(generate_pairs(protocol, cfg.val_pairs_per_protocol, seed=cfg.val_seed, split="val",
                                    n_objects=cfg.n_val_objects, n_distractor_objects=cfg.n_distractor_objects,
                                    scene_cfg=_scene_config(cfg)))
    return pairs
