"""The benchmark's shards: which pairs a shard owns, where its records go (append-only JSONL that
survives a kill), and how the shards of one run meet (torchrun's gloo barrier or file polling).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from regtool.errors import InputError

SHARD_DIR = "shards"


def parse_shard(text: str) -> tuple[int, int]:
    """"K/N" (0 <= K < N) -> (K, N)."""
    try:
        k_text, n_text = str(text).split("/")
        k, n = int(k_text), int(n_text)
    except ValueError as exc:
        raise InputError(f"--shard: expected K/N with integers, e.g. 0/4, got {text!r}") from exc
    if n < 1 or not 0 <= k < n:
        raise InputError(f"--shard: expected 0 <= K < N, got {text!r}")
    return k, n


def shard_from_env() -> tuple[int, int] | None:
    """(RANK, WORLD_SIZE) under torchrun, else None."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    return None


def shard_paths(out_dir: Path, k: int, n: int) -> tuple[Path, Path]:
    stem = Path(out_dir) / SHARD_DIR / f"shard-{k:04d}-of-{n:04d}"
    return stem.with_suffix(".jsonl"), stem.with_suffix(".meta.json")


def repair_jsonl(path: Path):
    """Cut a partial last line (a write interrupted by a kill) so appends start on a fresh line."""
    path = Path(path)
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def read_jsonl(path: Path) -> list[dict]:
    """Records of a JSONL file; a truncated last line (an interrupted write) is skipped."""
    records = []
    if not Path(path).exists():
        return records
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def wait_for_shards(out_dir, n: int, poll_s: float = 0.5, timeout_s: float | None = None):
    """Block until the N shard meta files of ``out_dir`` say finished (file polling)."""
    start = time.time()
    while True:
        missing = []
        for k in range(n):
            meta_path = shard_paths(Path(out_dir), k, n)[1]
            try:
                if not json.loads(meta_path.read_text()).get("finished"):
                    missing.append(k)
            except (OSError, json.JSONDecodeError):
                missing.append(k)
        if not missing:
            return
        if timeout_s is not None and time.time() - start > timeout_s:
            raise TimeoutError(f"shards {missing} of {n} did not finish in {timeout_s} s")
        time.sleep(poll_s)


def distributed_barrier() -> bool:
    """A gloo barrier when torchrun set up a rendezvous (MASTER_ADDR); False when there is none."""
    if "MASTER_ADDR" not in os.environ:
        return False
    import datetime

    import torch.distributed as dist

    initialised_here = not dist.is_initialized()
    if initialised_here:
        dist.init_process_group("gloo", timeout=datetime.timedelta(days=7))
    dist.barrier()
    if initialised_here:
        dist.destroy_process_group()
    return True
