"""``regtool train``: train the cvsi model (single process, or one process per device via torchrun).

    regtool train --config tiny --max-steps 5 --out runs/tiny
    regtool train --config default --out runs/default --resume          # continue after a stop
    regtool train --config default --out runs/b --resume-from runs/a/ckpt_best.pt
    regtool train --config my.yaml optim.lr=1e-4 model.dim=96          # dotted overrides
    torchrun --nproc_per_node 2 -m regtool train --config tiny --max-steps 5 --out runs/ddp
"""
from __future__ import annotations

import argparse
import json
import os

from regtool.train.config import TrainConfig, apply_overrides, config_names, load_config

FLAG_FIELDS = {          # CLI flag dest -> config field
    "max_steps": "max_steps",
    "out": "out",
    "device": "device",
    "amp": "amp",
    "seed": "seed",
    "batch_size": "optim.batch_size",
    "lr": "optim.lr",
    "num_workers": "data.num_workers",
    "val_every": "val_every",
    "num_threads": "num_threads",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="default",
                        help=f"named config ({', '.join(config_names())}) or a YAML file (default: default)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="dotted config overrides, e.g. optim.lr=1e-4 data.num_workers=2")
    parser.add_argument("--set", dest="set_overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a dotted override (repeatable), same as a positional KEY=VALUE")
    parser.add_argument("--out", help="run folder: checkpoints, logs, plots (default: the config's out)")
    parser.add_argument("--max-steps", type=int, help="total optimisation steps (the cosine schedule's length)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/ckpt_last.pt when it exists (else start fresh)")
    parser.add_argument("--resume-from", metavar="CKPT", help="continue from this training checkpoint")
    parser.add_argument("--stop-at-step", type=int, help="stop (with a checkpoint) at this step of the schedule")
    parser.add_argument("--device", help="auto | cpu | cuda | cuda:N")
    parser.add_argument("--amp", choices=("off", "bf16", "fp16"), help="mixed precision")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--batch-size", type=int, help="pairs per step and process")
    parser.add_argument("--lr", type=float)
    parser.add_argument("--num-workers", type=int, help="data loader worker processes per rank")
    parser.add_argument("--val-every", type=int, help="validate every N steps (0: never)")
    parser.add_argument("--num-threads", type=int, help="torch CPU threads per process (0: torch's choice)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as YAML and exit")
    parser.add_argument("--export-weights", nargs=2, metavar=("TRAIN_CKPT", "OUT_PT"),
                        help="write the model of a training checkpoint as inference weights and exit")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    config = load_config(args.config, list(args.overrides) + list(args.set_overrides))
    flags = {field: getattr(args, dest) for dest, field in FLAG_FIELDS.items() if getattr(args, dest, None) is not None}
    return apply_overrides(config, flags) if flags else config


def run(args: argparse.Namespace) -> int:
    if args.export_weights:
        from regtool.train.task import export_weights

        print(export_weights(*args.export_weights))
        return 0
    config = config_from_args(args)
    if args.print_config:
        print(config.to_yaml(), end="")
        return 0
    from regtool.train import train
    from regtool.train.distributed import launched_by_torchrun

    resume = args.resume_from or args.resume
    summary = train(config, resume=resume, stop_at_step=args.stop_at_step, progress=not args.no_progress)
    if not launched_by_torchrun() or os.environ.get("RANK") == "0":
        print(json.dumps({k: summary[k] for k in ("step", "best", "wall_s", "out")}, default=float))
    return 0
