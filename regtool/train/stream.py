"""The training stream: sample ``i`` is rendered under a seed of ``(data.seed, i)`` alone
(``StreamDataset``), and rank ``r`` of ``W`` reads stream positions ``(step * W + r) * B`` to
``... + B - 1`` (``StreamSampler``), so a resumed run sees the samples a straight one would.
"""
from __future__ import annotations

import contextlib
import random
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from regtool.errors import InputError


def sample_seed(base_seed: int, index: int) -> int:
    """A 63-bit seed for stream sample ``index`` (independent of worker, rank and resume)."""
    high, low = np.random.SeedSequence([int(base_seed) % 2**32, int(index)]).generate_state(2, np.uint32)
    return ((int(high) << 32) | int(low)) % (2**63 - 1)


@contextlib.contextmanager
def isolated_rng(seed: int):
    """Seed python/numpy/torch (CPU) for the block, then restore the previous generator states."""
    saved = (random.getstate(), np.random.get_state(), torch.get_rng_state())
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        random.setstate(saved[0])
        np.random.set_state(saved[1])
        torch.set_rng_state(saved[2])


class StreamDataset(Dataset):
    """Stream position ``i`` -> sample of ``base``, rendered under the seed ``sample_seed(seed, i)``.

    A finite ``base`` (a rendered cache, ``finite=True``) is walked in a fresh permutation per
    epoch; an on-the-fly ``base`` is indexed by the position itself.
    """

    def __init__(self, base: Dataset, seed: int, finite: bool = False):
        self.base = base
        self.seed = int(seed)
        self.finite = finite
        if finite and len(base) == 0:
            raise InputError("data: the training set is empty")

    def __len__(self) -> int:
        return 2**62

    def base_index(self, position: int) -> int:
        if not self.finite:
            return position
        n = len(self.base)
        epoch, offset = divmod(position, n)
        return int(np.random.default_rng([self.seed, epoch]).permutation(n)[offset])

    def __getitem__(self, position: int):
        with isolated_rng(sample_seed(self.seed, position)):
            return self.base[self.base_index(position)]


class StreamSampler(Sampler):
    """Endless stream positions of one rank, from optimisation step ``start_step`` on."""

    def __init__(self, batch_size: int, rank: int = 0, world_size: int = 1, start_step: int = 0):
        self.batch_size, self.rank, self.world_size, self.start_step = batch_size, rank, world_size, start_step

    def __iter__(self) -> Iterator[int]:
        step = self.start_step
        while True:
            first = (step * self.world_size + self.rank) * self.batch_size
            yield from range(first, first + self.batch_size)
            step += 1

    def __len__(self) -> int:
        return 2**62
