"""TrainConfig: every setting of a training run, nested dataclasses saved inside each checkpoint.

Sources, applied in this order (later wins):
1. a built-in named config (``"tiny"``: a few CPU steps in seconds; ``"default"``: the CPU-sized
   run that produces the shipped weights), or a YAML file whose optional ``base:`` key names one;
2. dotted overrides ``"optim.lr=1e-4"``, ``"model.dim=64"`` (values parsed as YAML scalars);
3. explicit CLI flags (``--max-steps``, ``--out``, ...), applied by ``regtool.train.cli``.

The loss weights lambda_RAGC and lambda_IVSP live in the model config (``model.lambda_ragc``,
``model.lambda_ivsp``, both 1 by default) because the model's loss reads them from there.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from regtool.errors import InputError
from regtool.models.config import ModelConfig

AMP_MODES = ("off", "bf16", "fp16")
DEVICES = ("auto", "cpu", "cuda")


@dataclass
class DataConfig:
    """Training and validation pairs (see ``regtool.train.data_source``).

    ``protocol_mix`` weights the training protocols of ``regtool.data.pairs``: ``mild`` are 0-90
    degree view pairs with mild (segmenter-like) query-mask noise, ``challenging`` are 60-90
    degree pairs with clutter and dilated query masks, ``view-pairs`` 0-90 degrees with clean
    masks. ``source`` is ``"on-the-fly"`` (every pair freshly rendered by the loader workers),
    ``"view-cache"`` (pairs drawn from per-object caches of rendered views, kept on disk in
    ``view_cache_dir``) or a directory written by ``regtool render`` (a rendered set, walked in a
    fresh order every epoch).

    Attributes:
        source: "on-the-fly", "view-cache" or a ``regtool render`` directory
        view_cache_dir: the folder the "view-cache" source keeps its caches in, shared by later
            runs; None: each loader worker renders its caches and keeps them in memory (an LRU)
        protocol_mix: training protocol name -> weight (the weights need not sum to 1)
        n_train_objects: procedural training objects the targets come from (the first ones)
        n_distractor_objects: further training objects used as clutter
        pool_size: > 0: the on-the-fly source cycles over this many distinct pairs; 0: every
            pair is new
        image_width: rendered image width (pixels)
        image_height: rendered image height (pixels)
        num_workers: data loader worker processes per rank (0: render in the training process)
        prefetch_factor: batches each worker prepares ahead (with num_workers > 0)
        seed: seed of the training stream (sample i is rendered from (seed, i) alone)
        camera_colour: each training view's colour through its own exposure, white-balance,
            saturation and gamma draw (``regtool.data.camera_colour``): the range of real cameras
        query_roll: probability that a training pair's query camera is rolled about its optical
            axis by 90, 180 or 270 deg (``regtool.data.roll``; 0: never): pairs turned in the
            image plane, as a phone held in portrait against a landscape reference
        val_protocols: validation protocols, on objects the training never sees
        val_pairs_per_protocol: validation pairs per protocol
        n_val_objects: validation objects the validation pairs come from
        val_seed: seed of the validation pairs
    """
    source: str = "on-the-fly"
    view_cache_dir: str | None = None
    protocol_mix: dict[str, float] = field(default_factory=lambda: {"mild": 0.7, "challenging": 0.3})
    n_train_objects: int = 2000
    n_distractor_objects: int = 8
    pool_size: int = 0
    image_width: int = 640
    image_height: int = 480
    num_workers: int = 2
    prefetch_factor: int = 2
    seed: int = 0
    camera_colour: bool = False
    query_roll: float = 0.0
    val_protocols: list[str] = field(default_factory=lambda: ["view-pairs", "challenging"])
    val_pairs_per_protocol: int = 32
    n_val_objects: int = 10
    val_seed: int = 1234


@dataclass
class OptimConfig:
    """Adam with linear warm-up, then cosine decay to ``min_lr_ratio * lr`` at ``max_steps``.

    Attributes:
        lr: peak learning rate (sized for short schedules; the paper uses 1e-4 over 440K steps)
        betas: Adam's betas
        weight_decay: Adam's weight decay
        warmup_steps: steps of the linear warm-up
        min_lr_ratio: the learning rate at ``max_steps``, as a fraction of ``lr``
        grad_clip_norm: gradient norm clipping (0: no clipping)
        batch_size: pairs per step and process (rank)
    """
    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    warmup_steps: int = 200
    min_lr_ratio: float = 0.01
    grad_clip_norm: float = 1.0
    batch_size: int = 8


@dataclass
class TrainConfig:
    """Every setting of a training run; saved in each checkpoint. Build one with ``load_config``.

    Attributes:
        name: the run's name (progress bar, plot title)
        model: the model's ModelConfig (``regtool.models.config``), e.g. ``model.use_cvsi``
        data: the training and validation pairs (DataConfig)
        optim: the optimiser and its schedule (OptimConfig)
        max_steps: total optimisation steps, the cosine schedule's length
        seed: seed of the initial weights (the same on every rank) and of each rank's draws
        device: "auto" (cuda when available), "cpu", "cuda" or "cuda:N"
        amp: mixed precision, "off" | "bf16" | "fp16" (fp16 uses a GradScaler on CUDA)
        num_threads: torch CPU threads per process (0: torch's choice)
        ddp_find_unused_parameters: DDP's find_unused_parameters (ablations switch whole
            branches off)
        val_every: validate every N steps and at the last step (0: never)
        log_every: a train_log.csv row (means over the last N steps) every N steps
        diag_every: per-loss gradient norms every N steps (0: never; single-process runs only)
        ckpt_every: write ckpt_last.pt every N steps (and at the end)
        best_metric: the validation metric (higher is better) that picks ckpt_best.pt
        plot: draw curves.png from the logs
        out: the run folder (checkpoints, logs, plots)
        init_weights: a training checkpoint or exported weights file whose model weights start
            this run (step 0, a fresh optimiser and schedule; ignored on resume): every tensor
            in it must exist in this model with the same shape, and the model's tensors it lacks
            (CVSI blocks added to a B0 model, say) keep their initialisation. None: random start
    """
    name: str = "default"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    max_steps: int = 4000
    seed: int = 0
    device: str = "auto"
    amp: str = "off"
    num_threads: int = 0
    ddp_find_unused_parameters: bool = True
    val_every: int = 250
    log_every: int = 10
    diag_every: int = 50
    ckpt_every: int = 25
    best_metric: str = "ar"
    plot: bool = True
    out: str = "runs/default"
    init_weights: str | None = None

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        if self.amp not in AMP_MODES:
            raise InputError(f"TrainConfig.amp: expected one of {AMP_MODES}, got {self.amp!r}")
        if not (self.device in DEVICES or self.device.startswith("cuda:")):
            raise InputError(f"TrainConfig.device: expected auto, cpu, cuda or cuda:N, got {self.device!r}")
        for name in ("max_steps", "log_every", "ckpt_every"):
            if int(getattr(self, name)) <= 0:
                raise InputError(f"TrainConfig.{name}: expected a positive integer, got {getattr(self, name)}")
        if self.val_every < 0:
            raise InputError(f"TrainConfig.val_every: expected >= 0, got {self.val_every}")
        if self.optim.lr <= 0 or self.optim.batch_size <= 0 or self.optim.warmup_steps < 0:
            raise InputError("TrainConfig.optim: expected lr > 0, batch_size > 0, warmup_steps >= 0")
        if not self.data.protocol_mix or any(w < 0 for w in self.data.protocol_mix.values()) \
                or sum(self.data.protocol_mix.values()) <= 0:
            raise InputError(f"TrainConfig.data.protocol_mix: expected non-negative weights with a "
                             f"positive sum, got {self.data.protocol_mix}")
        if not 0.0 <= self.data.query_roll <= 1.0:
            raise InputError(f"TrainConfig.data.query_roll: expected a probability in [0, 1], got {self.data.query_roll}")
        if self.data.num_workers < 0:
            raise InputError(f"TrainConfig.data.num_workers: expected >= 0, got {self.data.num_workers}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        return _build(cls, values, "TrainConfig")

    def to_yaml(self) -> str:
        return yaml.safe_dump(_yaml_ready(self.to_dict()), sort_keys=False)


def _yaml_ready(value):
    if isinstance(value, dict):
        return {k: _yaml_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_yaml_ready(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------
# named configs

SHIPPED_MODEL_CHANGES = dict(dim=64, heads=4, cvsi_dim=64, cvsi_heads=4, cvsi_blocks=2, decoder_depth=2,
                             geo_dim=16, use_fine=False, n_triplets=1000, n_hypotheses=200)

NAMED_CONFIGS: dict[str, dict] = {
    # The CPU-sized full model (coarse stage only, ICP refines; dim 64, batch 4, pairs drawn from
    # per-object view caches). The default weights (b0) are this config with use_cvsi, use_ragc
    # and use_ivsp off, resumed to 9000 steps; the full model (regtool 0.2.0's "full", no longer
    # shipped) is it with separate CVSI stacks and lambda_ivsp 0.1 (regtool/weights/MODEL_CARD.md).
    "default": {
        "name": "default",
        "model": ModelConfig.preset("default").replace(**SHIPPED_MODEL_CHANGES).to_dict(),
        "data": {"source": "view-cache", "n_train_objects": 240, "num_workers": 1,
                 "protocol_mix": {"mild": 0.5, "view-pairs": 0.2, "challenging": 0.3},
                 "val_pairs_per_protocol": 12},
        "optim": {"batch_size": 4, "lr": 5e-4, "warmup_steps": 100},
        "max_steps": 1400,
        "val_every": 500,
        "num_threads": 2,
    },
    "tiny": {
        "name": "tiny",
        "model": ModelConfig.preset("tiny").to_dict(),
        "data": {"n_train_objects": 4, "n_distractor_objects": 2, "image_width": 160, "image_height": 120,
                 "num_workers": 0, "val_pairs_per_protocol": 2, "n_val_objects": 2},
        "optim": {"batch_size": 2, "warmup_steps": 2},
        "max_steps": 10,
        "val_every": 10,                     # and at the last step
        "log_every": 1,
        "ckpt_every": 5,
        "num_threads": 1,
        "out": "runs/tiny",
    },
}


def config_names() -> list[str]:
    return sorted(NAMED_CONFIGS)


def named_config(name: str) -> TrainConfig:
    if name not in NAMED_CONFIGS:
        raise InputError(f"config: unknown named config {name!r}; available: {config_names()} "
                         f"or a path to a YAML file")
    return TrainConfig.from_dict(NAMED_CONFIGS[name])


def load_config(name_or_path: str | Path | None = "default", overrides: list[str] | None = None
                ) -> TrainConfig:
    """Named config or YAML file, then dotted ``key=value`` overrides -> validated TrainConfig."""
    values = _config_values(str(name_or_path) if name_or_path is not None else "default")
    for item in overrides or []:
        key, value = _parse_override(item)
        _set_dotted(values, key, value)
    return TrainConfig.from_dict(values)


def apply_overrides(config: TrainConfig, overrides: dict[str, object]) -> TrainConfig:
    """A new TrainConfig with ``{"optim.lr": 1e-4, ...}`` applied (values already typed)."""
    values = config.to_dict()
    for key, value in overrides.items():
        _set_dotted(values, key, value)
    return TrainConfig.from_dict(values)


def _config_values(name_or_path: str, _depth: int = 0) -> dict:
    if name_or_path in NAMED_CONFIGS:
        return named_config(name_or_path).to_dict()
    path = Path(name_or_path)
    if path.suffix.lower() not in (".yaml", ".yml") or not path.is_file():
        raise InputError(f"config: {name_or_path!r} is neither a named config {config_names()} "
                         f"nor an existing .yaml file")
    loaded = yaml.safe_load(path.read_text()) or {}
    if not isinstance(loaded, dict):
        raise InputError(f"config: {path} must hold a YAML mapping at the top level")
    base = loaded.pop("base", "default")
    if _depth > 8:
        raise InputError(f"config: {path}: 'base' chain too deep")
    values = _config_values(str(base if Path(str(base)).is_absolute() or str(base) in NAMED_CONFIGS
                                else path.parent / str(base)), _depth + 1)
    _merge(values, loaded, prefix="")
    return values


def _merge(into: dict, update: dict, prefix: str) -> None:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict) and key != "protocol_mix":
            _merge(into[key], value, prefix=f"{prefix}{key}.")
        else:
            into[key] = value


def _parse_override(item: str) -> tuple[str, object]:
    if "=" not in item:
        raise InputError(f"override {item!r}: expected KEY=VALUE, e.g. optim.lr=1e-4")
    key, raw = item.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise InputError(f"override {key}: cannot parse value {raw!r}: {exc}") from exc
    return key.strip(), value


def _set_dotted(values: dict, key: str, value) -> None:
    parts = key.split(".")
    node = values
    for i, part in enumerate(parts[:-1]):
        if not isinstance(node.get(part), dict):
            raise InputError(f"override {key}: {'.'.join(parts[:i + 1])!r} is not a config section")
        node = node[part]
    if parts[-1] not in node and not (len(parts) >= 2 and parts[-2] == "protocol_mix"):
        raise InputError(f"override {key}: unknown field {parts[-1]!r}; known: {sorted(node)}")
    node[parts[-1]] = value


# ---------------------------------------------------------------------------------------------
# typed construction from plain values (YAML, checkpoints)

def _build(cls, values: dict, where: str):
    if not isinstance(values, dict):
        raise InputError(f"{where}: expected a mapping, got {type(values).__name__}")
    if cls is ModelConfig:
        return ModelConfig.from_dict(dict(values))
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown}; known: {sorted(names)}")
    kwargs = {name: _coerce(hints[name], value, f"{where}.{name}") for name, value in values.items()}
    return cls(**kwargs)


def _coerce(hint, value, where: str):
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        return _coerce(non_none[0], value, where)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise InputError(f"{where}: expected true/false, got {value!r}")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except ValueError as exc:
            raise InputError(f"{where}: expected a number, got {value!r}") from exc
    if hint is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return str(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"{where}: expected a mapping, got {value!r}")
        return {str(k): _coerce(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if origin in (list, tuple):
        if isinstance(value, str) and origin is list:
            value = [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        if origin is tuple:
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_coerce(args[0], v, where) for v in value)
            if len(value) != len(args):
                raise InputError(f"{where}: expected {len(args)} values, got {value!r}")
            return tuple(_coerce(a, v, where) for a, v in zip(args, value))
        return [_coerce(args[0], v, where) for v in value]
    return value
