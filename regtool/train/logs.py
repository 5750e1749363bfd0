"""Run logs: CSV tables (one row per logged step), optional TensorBoard, and a PNG plot.

``train_log.csv``: step, wall_s, lr, then the loss terms (``total`` first).
``val_log.csv``: step, then the validation metrics (``ar``, ``ar_mssd``, ``ar_mspd``, ``add_s``,
per protocol ``<protocol>/ar`` ...). On resume, rows after the resumed step are dropped so the
logs continue as if the run had never stopped.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path


class CsvLog:
    """A CSV file of dict rows whose columns grow as new keys appear (the file is rewritten)."""

    def __init__(self, path: str | Path, resume_step: int | None = None):
        self.path = Path(path)
        self.rows: list[dict] = []
        if resume_step is not None and self.path.is_file():
            with self.path.open(newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if float(r["step"]) <= resume_step]
        self.columns: list[str] = []
        for row in self.rows:
            self._add_columns(row)
        self._write()

    def _add_columns(self, row: dict) -> bool:
        new = [k for k in row if k not in self.columns]
        self.columns.extend(new)
        return bool(new)

    def append(self, row: dict) -> None:
        self.rows.append(row)
        if self._add_columns(row):
            self._write()
        else:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=self.columns).writerow(row)

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns)
            if self.columns:
                writer.writeheader()
            writer.writerows(self.rows)

    def series(self, key: str) -> tuple[list[float], list[float]]:
        steps, values = [], []
        for row in self.rows:
            value = row.get(key, "")
            if value in ("", None):
                continue
            value = float(value)
            if math.isfinite(value):
                steps.append(float(row["step"]))
                values.append(value)
        return steps, values


class TensorBoardLog:
    """Scalars to TensorBoard when torch.utils.tensorboard (package tensorboard) is installed."""

    def __init__(self, log_dir: str | Path):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard not installed: CSV logs only
            self.writer = None
        else:
            self.writer = SummaryWriter(log_dir=str(log_dir))

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        if self.writer is None:
            return
        for key, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(float(value)):
                self.writer.add_scalar(f"{prefix}/{key}", float(value), step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def plot_curves(train_log: CsvLog, val_log: CsvLog, path: str | Path, title: str = "") -> Path:
    """PNG with the training losses (log scale) and the validation recalls against the step."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(12, 4.5))
    loss_keys = [k for k in train_log.columns
                 if k not in ("step", "wall_s", "lr", "grad_norm", "skipped") and not k.startswith("stat_")]
    for key in loss_keys:
        steps, values = train_log.series(key)
        if steps:
            ax_loss.plot(steps, values, label=key, lw=2.0 if key == "total" else 1.0)
    if any(v > 0 for k in loss_keys for v in train_log.series(k)[1]):
        ax_loss.set_yscale("symlog", linthresh=1e-2)
    ax_loss.set_xlabel("optimisation step")
    ax_loss.set_ylabel("training loss")
    ax_loss.set_title("training losses")
    ax_loss.grid(alpha=0.3)
    if loss_keys:
        ax_loss.legend(fontsize=7)

    val_keys = [k for k in val_log.columns if k in ("ar", "ar_mssd", "ar_mspd", "add_s")]
    for key in val_keys:
        steps, values = val_log.series(key)
        if steps:
            ax_val.plot(steps, values, marker="o", label=key)
    ax_val.set_xlabel("optimisation step")
    ax_val.set_ylabel("validation recall (unseen objects)")
    ax_val.set_ylim(0, 1)
    ax_val.set_title("validation")
    ax_val.grid(alpha=0.3)
    if val_keys and val_log.rows:
        ax_val.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
