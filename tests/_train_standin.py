"""A small stand-in task for the trainer tests (NOT shipped): an MLP regressing a translation.

Every sample is drawn from torch's global generator, so the trainer's per-sample seeding is what
makes the stream reproducible; the model uses dropout, so model-side randomness is exercised.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import Dataset


class NoisyLinearDataset(Dataset):
    def __len__(self):
        return 10**9

    def __getitem__(self, index):
        x = torch.randn(6)
        target = x[:3] * 0.5 - x[3:] * 0.25 + 0.01 * torch.randn(3)
        return {"x": x, "target": target}


class StandInTask:
    """TrainTask for the tests; ``dropout=0`` gives a deterministic model."""

    def __init__(self, dropout: float = 0.2, n_val_pairs: int = 4):
        self.dropout = dropout
        self.n_val_pairs = n_val_pairs

    def build_model(self):
        return nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Dropout(self.dropout), nn.Linear(16, 3))

    def model_config_dict(self):
        return {"kind": "stand-in", "dropout": self.dropout}

    def train_dataset(self):
        return NoisyLinearDataset()

    def collate(self, samples):
        return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}

    def forward(self, model, batch):
        return {"translation": model(batch["x"])}

    def compute_losses(self, outputs, batch):
        mse = ((outputs["translation"] - batch["target"]) ** 2).mean()
        return {"total": mse, "mse": mse}

    def validation_pairs(self):
        rng = np.random.default_rng(5)
        pairs = []
        for i in range(self.n_val_pairs):
            x = rng.normal(size=6).astype(np.float32)
            t = x[:3] * 0.5 - x[3:] * 0.25
            T_query = np.eye(4)
            T_query[:3, 3] = [0.0, 0.0, 0.5]
            T_ref = T_query.copy()
            T_ref[:3, 3] += 0.1 * t
            K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
            pairs.append(SimpleNamespace(
                x=x, T_query_m2c=T_query, T_ref_m2c=T_ref, model_points=rng.uniform(-0.05, 0.05, (50, 3)),
                symmetries=np.eye(4)[None], diameter=0.15, query=SimpleNamespace(K=K, width=640),
                protocol="view-pairs" if i % 2 == 0 else "challenging", rotation_deg=0.0, target=t))
        return pairs

    def pairs_to_batch(self, pairs):
        return {"x": torch.tensor(np.stack([p.x for p in pairs])),
                "target": torch.tensor(np.stack([p.target for p in pairs]), dtype=torch.float32)}

    def predicted_poses(self, model, outputs, batch, pairs):
        poses = []
        for t in outputs["translation"].detach().cpu().numpy():
            T = np.eye(4)
            T[:3, 3] = 0.1 * t
            poses.append(T)
        return poses


def ddp_worker(rank: int, world_size: int, port: int, out_dir: str, overrides: list[str]) -> None:
    """One gloo rank of a stand-in run (torch.multiprocessing.spawn target): writes its weights."""
    import os

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    from regtool.train.config import load_config
    from regtool.train.distributed import cleanup_distributed, init_distributed
    from regtool.train.trainer import Trainer

    info = init_distributed("cpu")
    try:
        trainer = Trainer(load_config("tiny", overrides), task=StandInTask(dropout=0.0), dist_info=info,
                          progress=False)
        trainer.fit()
        torch.save(trainer.model.state_dict(), os.path.join(out_dir, f"rank{rank}_weights.pt"))
    finally:
        cleanup_distributed()
