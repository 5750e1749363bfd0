"""Training checkpoints: everything needed to continue a run exactly, written atomically.

A checkpoint is a ``torch.save`` dict::

    format        "regtool-train-checkpoint", version 1
    model_config  ModelConfig.to_dict()  (the checkpoint rebuilds its own model)
    model         model state dict (unwrapped from DDP)
    train_config  TrainConfig.to_dict()
    optimizer, scheduler, scaler   their state dicts (scaler None without fp16)
    step          optimisation steps done
    rng           one entry per rank: python, numpy, torch CPU (and CUDA) generator states
    data          the training stream position (samples consumed per rank, base seed)
    best          {"metric": name, "value": float, "step": int} or None
    metrics       the last validation metrics

Files in the run folder: ``ckpt_last.pt`` (every ``ckpt_every`` steps and at the end) and
``ckpt_best.pt`` (best validation ``best_metric`` so far).
"""
from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from regtool.errors import InputError

FORMAT = "regtool-train-checkpoint"
VERSION = 1
LAST_NAME = "ckpt_last.pt"
BEST_NAME = "ckpt_best.pt"


def capture_rng_state() -> dict:
    """This process's python, numpy and torch (CPU, CUDA) generator states."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices) generators of this process."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` (see module doc) to ``path`` atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": VERSION, **payload}
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a training checkpoint written by ``save_checkpoint`` (CPU tensors)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint: {path} does not exist")
    from regtool.models.model import load_payload

    payload = load_payload(path, "checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"checkpoint: {path} is not a regtool training checkpoint")
    if payload.get("version", 0) > VERSION:
        raise InputError(f"checkpoint: {path} has format version {payload['version']}, "
                         f"newer than this regtool ({VERSION})")
    return payload


def resume_path(out_dir: str | Path, resume: str | Path | bool | None) -> Path | None:
    """The checkpoint ``--resume`` means: a file, or ``out_dir/ckpt_last.pt`` (None if absent)."""
    if resume in (None, False, ""):
        return None
    if resume is True or str(resume) in ("last", "auto"):
        candidate = Path(out_dir) / LAST_NAME
        return candidate if candidate.is_file() else None
    candidate = Path(resume)
    if candidate.is_dir():
        candidate = candidate / LAST_NAME
    if not candidate.is_file():
        raise InputError(f"resume: checkpoint {candidate} does not exist")
    return candidate


def load_initial_weights(model: torch.nn.Module, path: str | Path) -> list[str]:
    """Start ``model`` from the weights of a training checkpoint or an exported weights file.

    Every tensor of the file must exist in ``model`` with the same shape (InputError naming the
    first offenders otherwise); the model's tensors the file lacks keep their values. Returns the
    names of those tensors (sorted), so a caller can report what starts from scratch.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"init_weights: {path} does not exist")
    from regtool.models.model import CHECKPOINT_FORMAT, load_payload
    payload = load_payload(path, "init_weights")
    fmt = payload.get("format") if isinstance(payload, dict) else None
    if fmt == FORMAT:
        state = payload["model"]
    elif fmt == CHECKPOINT_FORMAT:
        state = payload["state_dict"]
    else:
        raise InputError(f"init_weights: {path} is neither a regtool training checkpoint nor exported weights")
    own = model.state_dict()
    unknown = sorted(k for k in state if k not in own)
    reshaped = sorted(k for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape))
    if unknown or reshaped:
        raise InputError(f"init_weights: {path} does not fit this model: tensors it lacks {unknown[:5]}, "
                         f"of another shape {reshaped[:5]}; build the model with the file's sizes")
    model.load_state_dict(state, strict=False)
    return sorted(k for k in own if k not in state)
