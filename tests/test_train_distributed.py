"""DDP over 2 gloo processes on the CPU: ranks stay identical and equal a single process with
the combined batch (rank r of W takes its own shard of the same sample stream)."""
from __future__ import annotations

import socket

import torch
import torch.multiprocessing as mp

from regtool.train.checkpoints import LAST_NAME, load_checkpoint
from regtool.train.config import load_config
from regtool.train.distributed import DistInfo, all_reduce_mean, init_distributed
from regtool.train.trainer import Trainer
from tests._train_standin import StandInTask, ddp_worker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def overrides(out, batch_size):
    return [f"out={out}", "max_steps=3", f"optim.batch_size={batch_size}", "optim.warmup_steps=1",
            "val_every=2", "log_every=1", "ckpt_every=3", "data.num_workers=0", "plot=false", "num_threads=1"]


def test_two_gloo_ranks_end_with_identical_weights_equal_to_one_process_with_twice_the_batch(tmp_path):
    ddp_dir = tmp_path / "ddp"
    ddp_dir.mkdir()
    mp.spawn(ddp_worker, args=(2, free_port(), str(ddp_dir), overrides(ddp_dir, 3)), nprocs=2, join=True)
    w0 = torch.load(ddp_dir / "rank0_weights.pt")
    w1 = torch.load(ddp_dir / "rank1_weights.pt")
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k

    single = Trainer(load_config("tiny", overrides(tmp_path / "single", 6)), task=StandInTask(dropout=0.0),
                     progress=False)
    single.fit()
    for k, v in single.model.state_dict().items():
        assert torch.allclose(v, w0[k], atol=1e-6), k
    # only rank 0 wrote the checkpoint, and it holds both ranks' generator states
    payload = load_checkpoint(ddp_dir / LAST_NAME)
    assert payload["step"] == 3 and len(payload["rng"]) == 2
    assert not torch.equal(payload["rng"][0]["torch"], payload["rng"][1]["torch"])


def test_single_process_needs_no_process_group(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    info = init_distributed("cpu")
    assert not info.is_distributed and info.is_main and info.world_size == 1
    assert all_reduce_mean({"a": 2.0}, DistInfo()) == {"a": 2.0}
