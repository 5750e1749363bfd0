"""Thread budgets: torch's intra-op threads during regtool's inference, Open3D's during ICP, and
the kept executors of the pool workers, the side work and ``map_with_helper``'s helper.

On a CPU that other processes keep busy, torch's OpenMP threads stall at their barriers: the
EfficientNet-Lite0 backbone took 4.2 s per batch of two crops with 2 threads and 0.07-0.11 s
with 1 thread on a loaded 2-core machine. regtool's learned
backends therefore run torch with ``num_threads`` threads (default 1, as many pool members run
concurrently on their own threads) and restore the caller's setting afterwards.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

DEFAULT_TORCH_THREADS = 1
_KEPT_EXECUTORS: dict = {}       # (thread name prefix, workers) -> ThreadPoolExecutor
_KEPT_LOCK = threading.Lock()


def kept_executor(prefix: str, workers: int) -> ThreadPoolExecutor:
    """The process's kept executor of ``workers`` threads named ``prefix`` (the pool members'
    "regtool-pool", the side work's "regtool-side"), made on first use and reused by every call."""
    with _KEPT_LOCK:
        key = (prefix, int(workers))
        if key not in _KEPT_EXECUTORS:
            _KEPT_EXECUTORS[key] = ThreadPoolExecutor(max_workers=int(workers), thread_name_prefix=prefix)
        return _KEPT_EXECUTORS[key]


def _forget_kept_executors() -> None:
    """In a forked child: threads do not survive ``fork``, so a kept executor would queue work that
    no thread runs (a hang); the child makes its own on first use, under a new lock (the parent
    may have held the old one while forking)."""
    global _KEPT_LOCK
    _KEPT_EXECUTORS.clear()
    _KEPT_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_kept_executors)


def map_with_helper(fn, items: list, prefix: str) -> list:
    """[fn(item) for item in items], the items shared between the calling thread and one kept
    helper thread named ``prefix`` (each takes the next item left): the same results in the same
    order, sooner where fn releases the GIL and a second core is free. One item or one core: all
    on the calling thread. Where the helper is busy elsewhere, the calling thread does every item
    and the helper's turn is cancelled."""
    if len(items) < 2 or available_cores() < 2:
        return [fn(item) for item in items]
    results, lock, taken = [None] * len(items), threading.Lock(), iter(range(len(items)))

    def work():
        while True:
            with lock:
                i = next(taken, None)
            if i is None:
                return
            results[i] = fn(items[i])

    helper = kept_executor(prefix, 1).submit(work)
    work()
    if not helper.cancel():
        helper.result()
    return results


def available_cores() -> int:
    """CPU cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def check_thread_count(value, name: str, allow_none: bool = True):
    """None (when allowed) or a positive int, else an InputError naming ``name``."""
    from regtool.errors import InputError

    if value is None and allow_none:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise InputError(f"{name}: expected {'None or ' if allow_none else ''}a positive integer, got {value!r}")
    return value


@contextmanager
def torch_threads(n: int | None):
    """Inside the block torch uses ``n`` intra-op threads (None: leave torch's setting); the
    previous count is restored on exit. Per calling thread for OpenMP builds, global otherwise."""
    if n is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if before != n:
            torch.set_num_threads(before)


@contextmanager
def open3d_threads(n: int):
    """Inside the block Open3D's CPU kernels use at most ``n`` threads; the previous limit is
    restored on exit. The limit is process-wide: Open3D work on other threads meanwhile gets it too."""
    from regtool._o3d import o3d

    before = o3d.utility.get_max_threads()
    if before != n:
        o3d.utility.set_max_threads(int(n))
    try:
        yield
    finally:
        if before != n:
            o3d.utility.set_max_threads(before)
