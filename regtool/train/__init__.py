"""Training of the cvsi model: config, trainer (one step() for training and validation, exact
resume, torch DDP via torchrun), checkpoints, logs, and the ``regtool train`` command.

    from regtool.train import load_config, train
    summary = train(load_config("tiny", ["optim.lr=1e-3"]), resume=True)
"""
from regtool.train.config import DataConfig, OptimConfig, TrainConfig, config_names, load_config, named_config


def train(config: TrainConfig, resume=None, stop_at_step: int | None = None, progress: bool = True) -> dict:
    """Train (or continue) a run described by ``config``; joins torchrun's process group when
    launched by torchrun. Returns {"step", "best", "metrics", "wall_s", "out"}."""
    from regtool.train.distributed import cleanup_distributed, init_distributed
    from regtool.train.trainer import Trainer

    info = init_distributed(config.device)
    try:
        return Trainer(config, dist_info=info, progress=progress).fit(resume=resume, stop_at_step=stop_at_step)
    finally:
        cleanup_distributed()


__all__ = ["DataConfig", "OptimConfig", "TrainConfig", "config_names", "load_config", "named_config", "train"]
