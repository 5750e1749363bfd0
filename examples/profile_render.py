"""Time (and optionally profile) `regtool render`: pairs/s including file writing.

    python examples/profile_render.py --pairs 40 --protocol view-pairs [--seed 0] [--out DIR]
                                      [--workers N] [--rgb-format png|jpg]
                                      [--profile 30] [--repeat 1]

Runs the render command in this process after the imports (reported apart) into a fresh output
directory per repeat, and prints per repeat: wall seconds of the command, pairs/s, and the CPU
seconds of this process (all threads) plus its finished child processes. ``--profile N`` prints the
N most expensive functions under cProfile (main process only; cProfile slows Python code down, so
time without it). To compare with another checkout, run this script with PYTHONPATH pointing at
that checkout's root, interleaved with this one in the same period (the machine may be loaded).
"""
from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--protocol", default="view-pairs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output directory (default: a temporary one, removed)")
    ap.add_argument("--workers", type=int, default=None, help="passed to `regtool render --workers` when given")
    ap.add_argument("--rgb-format", default=None, help="passed to `regtool render --rgb-format` when given")
    ap.add_argument("--profile", type=int, default=0, help="print the N top functions by cumulative time")
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args(argv)

    t0 = time.perf_counter()
    from regtool.data import cli
    import regtool.data.bop  # noqa: F401  (imported by the command; counted as import time)
    import regtool.data.pairs  # noqa: F401
    t_import = time.perf_counter() - t0
    print(f"imports: {t_import:.2f} s ({cli.__file__})")

    for rep in range(a.repeat):
        tmp = None
        if a.out is None:
            tmp = tempfile.mkdtemp(prefix="profile_render_")
            out = Path(tmp) / "out"
        else:
            out = Path(a.out) if a.repeat == 1 else Path(a.out) / f"rep{rep}"
            if out.exists():
                shutil.rmtree(out)
        args = ["--out", str(out), "--pairs", str(a.pairs), "--protocol", a.protocol, "--seed", str(a.seed)]
        if a.workers is not None:
            args += ["--workers", str(a.workers)]
        if a.rgb_format is not None:
            args += ["--rgb-format", a.rgb_format]
        parser = argparse.ArgumentParser()
        cli.add_arguments(parser)
        ns = parser.parse_args(args)
        c0, w0 = _cpu_s(), time.perf_counter()
        if a.profile:
            import cProfile
            import pstats

            prof = cProfile.Profile()
            prof.runcall(cli.run, ns)
        else:
            cli.run(ns)
        wall, cpu = time.perf_counter() - w0, _cpu_s() - c0
        print(f"repeat {rep}: {a.pairs} pairs {a.protocol} seed {a.seed}: {wall:.2f} s wall, "
              f"{a.pairs / wall:.2f} pairs/s, CPU {cpu:.2f} s ({cpu / a.pairs * 1e3:.0f} ms/pair)")
        if a.profile:
            pstats.Stats(prof).sort_stats("cumulative").print_stats(a.profile)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
