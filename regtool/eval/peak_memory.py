"""Peak resident memory of one call, sampled from /proc (Linux) by a background thread.

    result, peak_bytes = peak_rss_during(lambda: regtool.register(q, r))

peak_bytes: the highest resident set size seen while the call ran, minus the RSS just before it
(bytes, >= 0). Sampling every ``interval_s`` can miss a spike shorter than that, so it is a lower
bound; torch, Open3D and numpy allocations all count (unlike tracemalloc). Where /proc is
missing the peak is the process' max RSS growth from ``resource.getrusage`` (0 when the call
stays under an earlier maximum).
"""
from __future__ import annotations

import os
import threading

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def current_rss() -> int | None:
    """Resident set size of this process in bytes, or None where /proc/self/statm is missing."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    except OSError:
        return None


def _max_rss() -> int:
    import resource
    import sys

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss if sys.platform == "darwin" else rss * 1024


def peak_rss_during(fn, interval_s: float = 0.002):
    """Call ``fn()``; -> (its return value, peak RSS above the pre-call RSS in bytes)."""
    before = current_rss()
    if before is None:
        start = _max_rss()
        value = fn()
        return value, max(0, _max_rss() - start)
    peak = [before]
    done = threading.Event()

    def sample():
        while not done.wait(interval_s):
            rss = current_rss()
            if rss is not None and rss > peak[0]:
                peak[0] = rss
    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        value = fn()
    finally:
        done.set()
        thread.join()
    after = current_rss()
    return value, max(0, max(peak[0], after or 0) - before)
