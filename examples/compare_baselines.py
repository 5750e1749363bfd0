"""Compare regtool's methods on the bundled samples and on a rendered challenging set.

    python examples/compare_baselines.py                      # every method, 20 challenging pairs
    python examples/compare_baselines.py --pairs 100 --methods fpfh_ransac,ppf_icp,cvsi --refine icp

Writes one `regtool bench` report per data set under --out (Markdown + CSV tables like the
paper's Table I, rotation-bin and reliability plots, a failure gallery, per-pair errors) and prints
the AR tables. The challenging set follows the paper's protocol (60-90 degree reference gaps and
dilated query masks) on validation objects that training never saw. Reruns resume.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import regtool
from regtool.eval.bench import BenchSpec, run_bench

REPO = Path(__file__).resolve().parents[1]
BASELINES = ("fpfh_ransac", "fpfh_fgr", "ppf", "ppf_icp", "icp", "vfm_fpfh", "cvsi")


def data_sets(n_pairs: int) -> list[tuple[str, str, int | None]]:
    """(name, source for load_pairs, number of pairs) of each comparison."""
    sets = []
    samples = REPO / "data_samples"
    if (samples / "pairs.json").exists():
        sets.append(("data_samples", str(samples), None))
    else:
        print(f"skipping data_samples: {samples / 'pairs.json'} not found")
    sets.append(("challenging", "challenging", n_pairs))
    return sets


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default=",".join(BASELINES),
                        help="comma-separated; methods this install lacks are skipped")
    parser.add_argument("--pairs", type=int, default=20, help="pairs of the challenging set")
    parser.add_argument("--refine", default=None, help="refinement for every method, e.g. icp")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "compare_baselines")
    args = parser.parse_args(argv)

    available = set(regtool.methods())
    methods = [m for m in args.methods.split(",") if m in available]
    skipped = [m for m in args.methods.split(",") if m not in available]
    if skipped:
        print(f"skipping methods this install does not have: {skipped}")
    if not methods:
        raise SystemExit("no method to compare")
    for name, source, n_pairs in data_sets(args.pairs):
        spec = BenchSpec(methods=methods, data=source, n_pairs=n_pairs, refine=args.refine, seed=args.seed)
        out = run_bench(source, spec, args.out / name)
        print(f"\n== {name}: {out / 'report.md'}")
        print((out / "results.csv").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
