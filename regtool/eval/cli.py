"""``regtool bench``: run methods on the same pairs and write a report.

    regtool bench --data DIR_or_protocol --methods cvsi,fpfh_ransac,ppf_icp [--refine icp]
                  [--pairs N] [--seed S] [--shard K/N] --out REPORT_DIR
    regtool bench --merge --out REPORT_DIR            # report from the shards in REPORT_DIR
    regtool bench --data data_samples/real/ycbv_000629 --seeds 0,1,2 --out REPORT_DIR   # real queries, 3 method seeds
    regtool bench --data data_samples/real/ycbv_pairs --seeds 0,1,2 --out REPORT_DIR    # real query, real reference
    torchrun --nproc_per_node 4 -m regtool bench ...  # each rank one shard, rank 0 merges

A Slurm array runs ``--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`` per task, then one
``--merge``. Interrupted runs resume: rerun the same command.
"""
from __future__ import annotations

import argparse
import json

from regtool.data.pair_types import PROTOCOLS
from regtool.errors import InputError

DEFAULT_METHODS = "cvsi,fpfh_ransac,fpfh_fgr,ppf,ppf_icp"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.replace("``", "")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--data", help="a directory written by `regtool render`, a real frame folder "
                                       "(scene.json), a real-reference pair list (a pairs.json naming "
                                       f"real frame folders), a protocol name ({', '.join(PROTOCOLS)}), "
                                       "ref-set-1, ref-set-2 or ref-set-4, or several separated by commas")
    parser.add_argument("--methods", default=DEFAULT_METHODS, help=f"comma-separated (default {DEFAULT_METHODS})")
    parser.add_argument("--refine", default=None, help="refinement after every method, e.g. icp")
    parser.add_argument("--pairs", type=int, default=None, help="evaluate the first N pairs only")
    parser.add_argument("--seed", type=int, default=0, help="seed for pair sampling and every method")
    parser.add_argument("--seeds", default=None,
                        help="S1,S2,...: repeat every method with these method seeds on the pairs of --seed "
                             "(reports OUT/seed_S, mean and spread in OUT/seeds.md)")
    parser.add_argument("--shard", default=None, help="K/N: evaluate shard K (0-based) of N and stop")
    parser.add_argument("--merge", action="store_true", help="only build the report from the shards in --out")
    parser.add_argument("--out", required=True, help="report directory")
    parser.add_argument("--gallery", type=int, default=8, help="failure overlays per method (default 8)")
    parser.add_argument("--options", default=None,
                        help='backend options as JSON per method, e.g. \'{"ppf": {"voxel_rel": 0.04}}\'')
    parser.add_argument("--overwrite", action="store_true", help="discard earlier results of these shards")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _spec_from_args(args):
    import regtool
    from regtool.api import check_register_options
    from regtool.cli_register import parse_method_options
    from regtool.eval.bench import BenchSpec
    from regtool.refine import REFINE_METHODS

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods:
        raise InputError("--methods: expected at least one method name")
    unknown = [m for m in methods if m not in regtool.methods()]
    if unknown:
        raise InputError(f"--methods: unknown {unknown}; available: {regtool.methods()}")
    if args.refine is not None and args.refine not in REFINE_METHODS:
        raise InputError(f"--refine: expected one of {list(REFINE_METHODS)}, got {args.refine!r}")
    if args.pairs is not None and args.pairs < 1:
        raise InputError(f"--pairs: expected a positive number, got {args.pairs}")
    # the methods given options only, so that a run's settings (checked on resuming) stay as given
    options = {name: opts for name, opts in parse_method_options(args.options, methods, methods_flag="--methods").items()
               if opts}
    for name in methods:     # a misspelt option fails here, not on every pair
        check_register_options(name, refine=args.refine, **options.get(name, {}))
    return BenchSpec(methods=methods, data=str(args.data), n_pairs=args.pairs, refine=args.refine,
                     seed=args.seed, gallery_size=args.gallery, options=options)


def run(args: argparse.Namespace) -> int:
    from regtool.eval import bench

    if args.merge:
        out = bench.merge(args.out)
        print(f"report: {out / 'report.md'}")
        return 0
    if not args.data:
        raise InputError("--data: required (a rendered directory or a protocol name) unless --merge")
    spec = _spec_from_args(args)
    if args.seeds:
        from regtool.eval.seeds import parse_seeds, run_seeds

        seeds = parse_seeds(args.seeds)
        if args.shard:
            raise InputError("--seeds: not with --shard (run one --seed per shard job instead)")
        out = run_seeds(args.data, spec, args.out, seeds, progress=not args.no_progress, overwrite=args.overwrite)
        print((out / "seeds.md").read_text())
        print(f"report: {out / 'seeds.md'}")
        return 0
    shard = bench.parse_shard(args.shard) if args.shard else None
    out = bench.run_bench(args.data, spec, args.out, shard=shard, progress=not args.no_progress,
                          overwrite=args.overwrite)
    if out is not None:
        print(f"report: {out / 'report.md'}")
    elif shard is not None:
        print(f"shard {shard[0]}/{shard[1]} done; when every shard is done: "
              f"regtool bench --merge --out {args.out}")
    return 0


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """``regtool eval``: a trained cvsi checkpoint on validation pairs (a bench of one method)."""
    parser.add_argument("--weights", required=True, help="cvsi checkpoint (model weights or a training checkpoint export)")
    parser.add_argument("--data", default="view-pairs", help="a rendered directory or a protocol name (default view-pairs)")
    parser.add_argument("--pairs", type=int, default=None, help="evaluate the first N pairs only")
    parser.add_argument("--refine", default=None, help="refinement after cvsi, e.g. icp")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learned-only", action="store_true", help="no training-free pose in the hypothesis pool")
    parser.add_argument("--out", required=True, help="report directory")


def run_eval(args: argparse.Namespace) -> int:
    options = {"weights": args.weights}
    if args.learned_only:
        options["pool"] = None
    bench_args = argparse.Namespace(data=args.data, methods="cvsi", refine=args.refine, pairs=args.pairs,
                                    seed=args.seed, shard=None, merge=False, out=args.out, gallery=8,
                                    options=json.dumps({"cvsi": options}), overwrite=False, no_progress=False)
    return run(bench_args)
