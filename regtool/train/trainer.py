"""Trainer: one ``step()`` for training and validation, exact resume, torch DDP via torchrun.

What is trained and on which data comes from a task object (``TrainTask``; the CVSI one is
``regtool.train.task.CvsiTask``), so the loop itself is model-agnostic::

    trainer = Trainer(config)                # task defaults to CvsiTask(config)
    summary = trainer.fit(resume=True)       # continues out/ckpt_last.pt when it exists

Determinism: training sample ``i`` of the stream is rendered from a seed derived from
``(data.seed, i)`` only (``StreamDataset``), rank ``r`` of ``W`` takes stream samples
``(step * W + r) * B ... + B - 1`` (``StreamSampler``), and checkpoints hold every generator
state, so N straight steps and k steps + resume + N - k steps give the same weights.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset

from regtool.errors import InputError
import regtool.train.checkpoints as ckpt
from regtool.train.config import TrainConfig
from regtool.train.stream import StreamDataset, StreamSampler, isolated_rng, sample_seed  # noqa: F401
from regtool.train.distributed import (DistInfo, all_gather_objects, all_reduce_mean, barrier,
                                       init_distributed)
from regtool.train.logs import CsvLog, TensorBoardLog, plot_curves
from regtool.train.validation import pair_errors, summarize


class TrainTask(Protocol):
    """What the trainer needs from a model + data combination (optional: ``setup()``, called
    before the seeded ``build_model``; ``export_model(model, path)`` at the end of training)."""

    def build_model(self) -> nn.Module: ...
    def model_config_dict(self) -> dict: ...
    def train_dataset(self) -> Dataset: ...                        # __getitem__(i): one sample
    def collate(self, samples: list) -> Any: ...
    def forward(self, model: nn.Module, batch) -> Any: ...         # model outputs
    def compute_losses(self, outputs, batch) -> dict[str, torch.Tensor]: ...   # "total" included
    def validation_pairs(self) -> list: ...                        # Pair-like ground truth
    def pairs_to_batch(self, pairs: list) -> Any: ...                # None: no usable pair
    def predicted_poses(self, model, outputs, batch, pairs) -> list: ...   # (4, 4) T_ref_from_query or None


# ---------------------------------------------------------------------------------------------
# optimisation

def lr_factor(step: int, warmup_steps: int, max_steps: int, min_ratio: float) -> float:
    """Linear warm-up to 1 over ``warmup_steps``, then cosine to ``min_ratio`` at ``max_steps``."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, max_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def move_to_device(value, device: torch.device):
    """Tensors inside nested dicts/lists/tuples moved to ``device``; other values untouched."""
    if torch.is_tensor(value):
        return value.to(device, non_blocking=True)
    if isinstance(value, dict):
        return {k: move_to_device(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)) and not hasattr(value, "_fields"):
        return type(value)(move_to_device(v, device) for v in value)
    return value


@dataclass
class StepResult:
    losses: dict[str, float]
    outputs: Any = None
    grad_norm: float | None = None        # before clipping
    skipped: bool = False                 # non-finite loss or gradient: no update was made


class Trainer:
    def __init__(self, config: TrainConfig, task: TrainTask | None = None, dist_info: DistInfo | None = None,
                 progress: bool = True):
        self.config = config
        self.dist = dist_info or init_distributed(config.device)
        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        self.out_dir = Path(config.out)
        self.progress = progress
        if task is None:
            from regtool.train.task import CvsiTask
            task = CvsiTask(config)
        self.task = task

        setup = getattr(task, "setup", None)
        if setup is not None:        # frozen parts first: building them may draw random numbers
            setup()
        ckpt.seed_everything(config.seed)                    # identical initial weights on every rank
        model = task.build_model()
        self.initialised_from_scratch: list[str] = []      # tensors init_weights did not provide
        if config.init_weights:
            self.initialised_from_scratch = ckpt.load_initial_weights(model, config.init_weights)
            if self.dist.is_main:
                print(f"init_weights: {config.init_weights}; {len(self.initialised_from_scratch)} tensors of "
                      f"this model start from their initialisation", flush=True)
        model = model.to(self.dist.device)
        self.model = model
        self.ddp_model: nn.Module = model
        if self.dist.is_distributed:
            self.ddp_model = nn.parallel.DistributedDataParallel(
                model, device_ids=[self.dist.device.index] if self.dist.device.type == "cuda" else None,
                find_unused_parameters=config.ddp_find_unused_parameters)
        params = [p for p in model.parameters() if p.requires_grad]
        opt = config.optim
        self.optimizer = torch.optim.Adam(params, lr=opt.lr, betas=tuple(opt.betas), weight_decay=opt.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, opt.warmup_steps, config.max_steps, opt.min_lr_ratio))
        self.amp_dtype = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}[config.amp]
        self.scaler = torch.amp.GradScaler("cuda") if (config.amp == "fp16" and self.dist.device.type == "cuda") else None
        self.step_count = 0
        self.elapsed_before = 0.0          # training wall time of earlier sessions (s)
        self._session_start = time.perf_counter()
        self.best: dict | None = None
        self.last_metrics: dict = {}
        ckpt.seed_everything(config.seed + 7919 * (self.dist.rank + 1))   # per-rank stochasticity

    # -----------------------------------------------------------------------------------------
    def step(self, batch, train: bool = True) -> StepResult:
        """One forward pass + losses; with ``train`` also backward, clipping and an optimiser step.

        Validation calls it with ``train=False``: eval mode, no gradients, same forward and losses.
        """
        model = self.ddp_model if train else self.model
        model.train(train)
        batch = move_to_device(batch, self.dist.device)
        autocast = torch.autocast(self.dist.device.type, dtype=self.amp_dtype, enabled=self.amp_dtype is not None)
        with torch.set_grad_enabled(train), autocast:
            outputs = self.task.forward(model, batch)
            losses = self.task.compute_losses(outputs, batch)
        total = losses["total"]
        grad_norm = None
        skipped = False
        diagnostics = {}
        if train and self._diagnostics_due():
            diagnostics = loss_gradient_norms(losses, self.task.parameter_groups(self.model),
                                              self.task.loss_groups(losses))
        if train:
            self.optimizer.zero_grad(set_to_none=True)
            if self.scaler is not None:
                self.scaler.scale(total).backward()
                self.scaler.unscale_(self.optimizer)
            else:
                total.backward()
            params = [p for p in self.model.parameters() if p.requires_grad]
            max_norm = self.config.optim.grad_clip_norm if self.config.optim.grad_clip_norm > 0 else float("inf")
            norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
            grad_norm = float(norm)
            if self.scaler is not None:
                self.scaler.step(self.optimizer)      # skips non-finite gradients itself
                self.scaler.update()
            elif math.isfinite(grad_norm) and bool(torch.isfinite(total.detach())):
                self.optimizer.step()
            else:                                     # a NaN/inf loss must not poison a long run
                skipped = True
                self.optimizer.zero_grad(set_to_none=True)
            with warnings.catch_warnings():           # a skipped update still advances the schedule
                warnings.filterwarnings("ignore", message="Detected call of", category=UserWarning)
                self.scheduler.step()
            self.step_count += 1
        values = {k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in losses.items()}
        values.update(diagnostics)
        return StepResult(losses=values, outputs=outputs, grad_norm=grad_norm, skipped=skipped)

    def _diagnostics_due(self) -> bool:
        """Gradient diagnostics need extra backward passes outside DDP's reducer: single process
        only, every ``diag_every`` steps, for tasks that name their parameter and loss groups."""
        every = self.config.diag_every
        return (every > 0 and self.step_count % every == 0 and not self.dist.is_distributed
                and hasattr(self.task, "parameter_groups") and hasattr(self.task, "loss_groups"))

    # -----------------------------------------------------------------------------------------
    def train_loader(self) -> DataLoader:
        cfg = self.config
        base = self.task.train_dataset()
        finite = bool(getattr(base, "finite", False))
        dataset = StreamDataset(base, seed=cfg.data.seed, finite=finite)
        sampler = StreamSampler(cfg.optim.batch_size, self.dist.rank, self.dist.world_size, self.step_count)
        workers = cfg.data.num_workers
        return DataLoader(
            dataset, batch_size=cfg.optim.batch_size, sampler=sampler, collate_fn=self.task.collate,
            num_workers=workers, prefetch_factor=cfg.data.prefetch_factor if workers > 0 else None,
            persistent_workers=False, pin_memory=self.dist.device.type == "cuda",
            worker_init_fn=_worker_init if workers > 0 else None,
            # the loader's own generator: making its iterator never draws from the global stream
            generator=torch.Generator().manual_seed(cfg.data.seed + self.dist.rank))

    def validate(self) -> dict[str, float]:
        """Validation on the task's pairs of unseen objects: losses and pose recalls, all ranks."""
        pairs = self.task.validation_pairs()
        mine = pairs[self.dist.rank::self.dist.world_size]
        batch_size = self.config.optim.batch_size
        rows, loss_sums, n_batches = [], {}, 0
        with isolated_rng(self.config.data.val_seed):
            for i in range(0, len(mine), batch_size):
                chunk = mine[i:i + batch_size]
                batch = self.task.pairs_to_batch(chunk)
                if batch is None:                   # no usable view in the chunk: all failures
                    rows.extend(pair_errors(None, pair) for pair in chunk)
                    continue
                result = self.step(batch, train=False)
                for k, v in result.losses.items():
                    loss_sums[k] = loss_sums.get(k, 0.0) + v
                n_batches += 1
                poses = self.task.predicted_poses(self.model, result.outputs, batch, chunk)
                rows.extend(pair_errors(T, pair) for T, pair in zip(poses, chunk))
        parts = all_gather_objects((rows, loss_sums, n_batches), self.dist)
        metrics = summarize([r for part_rows, _, _ in parts for r in part_rows])
        total_batches = max(1, sum(n for _, _, n in parts))
        for key in sorted({k for _, sums, _ in parts for k in sums}):
            metrics[f"loss_{key}"] = sum(sums.get(key, 0.0) for _, sums, _ in parts) / total_batches
        return metrics

    # -----------------------------------------------------------------------------------------
    def state_payload(self) -> dict:
        """Checkpoint payload; collective (every rank must call it: RNG states are gathered)."""
        rng_states = all_gather_objects(ckpt.capture_rng_state(), self.dist)
        return {
            "model_config": self.task.model_config_dict(),
            "model": self.model.state_dict(),
            "train_config": self.config.to_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "step": self.step_count,
            "rng": rng_states,
            "data": {"seed": self.config.data.seed, "world_size": self.dist.world_size,
                     "batch_size": self.config.optim.batch_size,
                     "samples_per_rank": self.step_count * self.config.optim.batch_size},
            "best": self.best,
            "metrics": self.last_metrics,
            "elapsed_s": self.elapsed_s(),
        }

    def elapsed_s(self) -> float:
        """Training wall time over all sessions of this run (s)."""
        return self.elapsed_before + time.perf_counter() - self._session_start

    def save(self, name: str = ckpt.LAST_NAME) -> Path | None:
        payload = self.state_payload()
        path = None
        if self.dist.is_main:
            path = ckpt.save_checkpoint(self.out_dir / name, payload)
        barrier(self.dist)
        return path

    def load(self, path: str | Path) -> None:
        payload = ckpt.load_checkpoint(path)
        normalise = getattr(self.task, "normalised_model_config", None)   # fills fields added since
        saved = normalise(payload["model_config"]) if normalise else payload["model_config"]
        current = self.task.model_config_dict()
        changed = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
        if changed:
            raise InputError(f"resume: the model config differs from the checkpoint's ({path}) in "
                             f"{changed}; resume with the same model settings or start a new --out")
        self.model.load_state_dict(payload["model"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        if self.scaler is not None and payload.get("scaler"):
            self.scaler.load_state_dict(payload["scaler"])
        self.step_count = int(payload["step"])
        # this config's schedule at the resumed step (max_steps may have been changed)
        for group, base_lr, fn in zip(self.optimizer.param_groups, self.scheduler.base_lrs, self.scheduler.lr_lambdas):
            group["lr"] = base_lr * fn(self.scheduler.last_epoch)
        self.elapsed_before = float(payload.get("elapsed_s", 0.0))
        self.best = payload.get("best")
        self.last_metrics = payload.get("metrics") or {}
        rng = payload["rng"]
        if len(rng) == self.dist.world_size:
            ckpt.restore_rng_state(rng[self.dist.rank])
        else:   # a different number of ranks: the stream stays exact, model-side noise re-seeded
            ckpt.seed_everything(self.config.seed + 7919 * (self.dist.rank + 1) + self.step_count)

    # -----------------------------------------------------------------------------------------
    def fit(self, resume: str | Path | bool | None = None, stop_at_step: int | None = None) -> dict:
        """Train to ``config.max_steps`` (or stop early at ``stop_at_step`` of the same schedule,
        with a checkpoint); returns {"step", "best", "metrics", "wall_s", "out"}."""
        cfg = self.config
        end = cfg.max_steps if stop_at_step is None else min(cfg.max_steps, int(stop_at_step))
        main = self.dist.is_main
        if main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "config.yaml").write_text(cfg.to_yaml())
        start_path = ckpt.resume_path(self.out_dir, resume)
        if start_path is not None:
            self.load(start_path)
        train_log = CsvLog(self.out_dir / "train_log.csv", resume_step=self.step_count) if main else None
        val_log = CsvLog(self.out_dir / "val_log.csv", resume_step=self.step_count) if main else None
        tb = TensorBoardLog(self.out_dir / "tensorboard") if main else None
        t0 = self._session_start = time.perf_counter()
        bar = _progress_bar(cfg.max_steps, self.step_count, enabled=main and self.progress, desc=cfg.name)
        batches = iter(self.train_loader()) if self.step_count < end else iter(())
        window: dict[str, list[float]] = {}
        try:
            for batch in batches:
                if self.step_count >= end:
                    break
                lr = self.optimizer.param_groups[0]["lr"]
                result = self.step(batch, train=True)
                for k, v in result.losses.items():
                    window.setdefault(k, []).append(v)
                if result.grad_norm is not None:
                    window.setdefault("grad_norm", []).append(result.grad_norm)
                window.setdefault("skipped", []).append(float(result.skipped))
                step = self.step_count
                if step % cfg.log_every == 0 or step == end:
                    means = all_reduce_mean({k: float(np.mean(v)) for k, v in window.items()}, self.dist)
                    window = {}
                    if main:
                        row = {"step": step, "wall_s": round(self.elapsed_s(), 3), "lr": lr, **means}
                        train_log.append(row)
                        tb.scalars("train", {"lr": lr, **means}, step)
                        bar.set_postfix(loss=f"{means.get('total', float('nan')):.4f}", lr=f"{lr:.2e}")
                if cfg.val_every and (step % cfg.val_every == 0 or step == cfg.max_steps):
                    self._validate_and_keep_best(step, val_log, tb)
                if step % cfg.ckpt_every == 0 or step == end:
                    self.save(ckpt.LAST_NAME)
                    if main and cfg.plot:
                        plot_curves(train_log, val_log, self.out_dir / "curves.png", title=cfg.name)
                bar.update(1)
                if step >= end:
                    break
        finally:
            bar.close()
            if tb is not None:
                tb.close()
            _shutdown_loader(batches)
        if main and cfg.plot and train_log.rows:
            plot_curves(train_log, val_log, self.out_dir / "curves.png", title=cfg.name)
        if main and self.step_count >= cfg.max_steps:
            self.task_export_final()
        barrier(self.dist)
        return {"step": self.step_count, "best": self.best, "metrics": self.last_metrics,
                "wall_s": time.perf_counter() - t0, "elapsed_s": self.elapsed_s(), "out": str(self.out_dir)}

    def _validate_and_keep_best(self, step: int, val_log: CsvLog | None, tb: TensorBoardLog | None) -> None:
        metrics = self.validate()
        self.last_metrics = metrics
        if self.dist.is_main:
            val_log.append({"step": step, **metrics})
            tb.scalars("val", metrics, step)
        value = metrics.get(self.config.best_metric)
        if value is not None and math.isfinite(value) and (self.best is None or value > self.best["value"]):
            self.best = {"metric": self.config.best_metric, "value": float(value), "step": step}
            self.save(ckpt.BEST_NAME)

    def task_export_final(self) -> None:
        """Let the task write an inference checkpoint (e.g. ``model_final.pt``) next to the logs."""
        export = getattr(self.task, "export_model", None)
        if export is not None:
            export(self.model, self.out_dir / "model_final.pt")


def loss_gradient_norms(losses: dict, parameter_groups: dict, loss_groups: dict) -> dict[str, float]:
    """The L2 norm of each loss group's gradient on each parameter group, before clipping.

    losses: the step's loss tensors (graph kept); parameter_groups: name -> list of parameters;
    loss_groups: name -> list of loss keys summed into that group -> {"stat_grad_<loss>_<params>":
    norm}. The graph is retained for the step's own backward pass."""
    out = {}
    for loss_name, keys in loss_groups.items():
        terms = [losses[k] for k in keys if k in losses and torch.is_tensor(losses[k]) and losses[k].requires_grad]
        if not terms:
            continue
        loss = sum(terms)
        for group, params in parameter_groups.items():
            params = [p for p in params if p.requires_grad]
            if not params:
                continue
            grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
            sq = sum(float(g.detach().pow(2).sum()) for g in grads if g is not None)
            out[f"stat_grad_{loss_name}_{group}"] = math.sqrt(sq)
    return out


def _worker_init(worker_id: int) -> None:
    torch.set_num_threads(1)


def _progress_bar(total: int, initial: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, disable=not enabled, desc=f"train {desc}", unit="step",
                dynamic_ncols=True)


def _shutdown_loader(iterator) -> None:
    """Stop the workers of an endless DataLoader iterator now rather than at garbage collection."""
    shutdown = getattr(iterator, "_shutdown_workers", None)
    if shutdown is not None:
        shutdown()
