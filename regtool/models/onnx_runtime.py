"""The frozen EfficientNet-Lite0 backbone's stage maps on a CPU through ONNX Runtime (opt-in).

On one CPU thread the backbone stage of a view-pair call took 0.019 s through ONNX Runtime
against 0.032 s through torch (docs/speed.md#the-backbone-through-onnx-runtime-opt-in). The graph
is exported in memory from the torch module itself on first use (a second or two, once per
process, per backbone and per thread count), so the maps are the torch backbone's to float rounding (~1e-6
relative) and the weights stay where they were loaded from: nothing is written to disk. Where
torch's exporter or ``onnxruntime`` is missing (``pip install "regtool[onnx]"``), or the export
fails, the torch path runs, with one warning that says why.

``CPU_RUNTIME``: "torch" (default) or "onnxruntime"; its default comes from the environment
variable ``REGTOOL_CPU_RUNTIME``. Not the default because the rounding moved one of 108 real-query
poses (the measurement is in docs/speed.md). A GPU tensor always takes the torch path.
"""
from __future__ import annotations

import io
import os
import threading
import warnings
import weakref

import torch
import torch.nn as nn

CPU_RUNTIMES = ("onnxruntime", "torch")
CPU_RUNTIME = os.environ.get("REGTOOL_CPU_RUNTIME", "torch")

_LOCK = threading.Lock()          # torch's exporter keeps process-wide state: one export at a time
_SESSIONS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()    # backbone -> {key: session}
_FAILED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()      # backbone -> why not


class _StageGraph(nn.Module):
    """What the exported graph computes: normalised images (B, 3, H, W) -> the stage maps."""

    def __init__(self, backbone: nn.Module):
        super().__init__()
        self.backbone = backbone

    def forward(self, images: torch.Tensor):
        return tuple(self.backbone.stage_features(images))


def _version(tensor: torch.Tensor) -> int:
    try:
        return tensor._version
    except RuntimeError:      # an inference-mode tensor keeps no version counter
        return 0


def _weights_version(backbone: nn.Module) -> int:
    """Changes whenever a parameter or buffer is modified in place (``load_state_dict`` included;
    not tensors made under ``torch.inference_mode``, which keep no version counter)."""
    return sum(_version(t) for t in backbone.parameters()) + sum(_version(t) for t in backbone.buffers())


def _export(backbone: nn.Module, threads: int):
    """-> an onnxruntime InferenceSession of ``backbone.stage_features`` on ``threads`` threads."""
    import onnxruntime

    buffer = io.BytesIO()
    kwargs = dict(opset_version=17, input_names=["images"], output_names=["s8", "s16", "s32"],
                  dynamic_axes={"images": {0: "batch", 2: "height", 3: "width"}})
    graph = _StageGraph(backbone).eval()
    example = torch.zeros(1, 3, 224, 224)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(graph, (example,), buffer, dynamo=False, **kwargs)
        except TypeError:        # a torch from before the ``dynamo`` switch: its exporter is this one
            torch.onnx.export(graph, (example,), buffer, **kwargs)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    return onnxruntime.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])


def _session(backbone: nn.Module):
    """The backbone's session for torch's current thread count and its current weights, or None."""
    if backbone in _FAILED:          # the export failed once (and warned): torch from now on
        return None
    key = (torch.get_num_threads(), _weights_version(backbone))
    sessions = _SESSIONS.get(backbone, {})
    if key in sessions:
        return sessions[key]
    with _LOCK:
        if backbone in _FAILED:      # another thread's export failed meanwhile
            return None
        sessions = _SESSIONS.setdefault(backbone, {})
        if key not in sessions:
            try:
                sessions[key] = _export(backbone, key[0])
            except Exception as exc:     # no onnxruntime / onnx, or an exporter that cannot: torch runs
                _FAILED[backbone] = f"{type(exc).__name__}: {exc}"
                warnings.warn(f"regtool: the backbone runs on torch, not ONNX Runtime ({_FAILED[backbone]})",
                              RuntimeWarning, stacklevel=3)
                return None
        return sessions[key]


def cpu_stage_maps(backbone: nn.Module, images: torch.Tensor) -> list[torch.Tensor] | None:
    """Normalised images (B, 3, H, W) float32 on the CPU -> the backbone's stage maps computed by
    ONNX Runtime ([(B, 40, H/8, W/8), (B, 112, H/16, W/16), (B, 320, H/32, W/32)] for
    EfficientNet-Lite0), or None where the torch path is to run (``CPU_RUNTIME`` "torch", a GPU
    tensor, no working ONNX Runtime); an InputError for a ``CPU_RUNTIME`` of another name."""
    if CPU_RUNTIME not in CPU_RUNTIMES:
        from regtool.errors import InputError

        raise InputError(f"REGTOOL_CPU_RUNTIME / regtool.models.onnx_runtime.CPU_RUNTIME: expected one of "
                         f"{CPU_RUNTIMES}, got {CPU_RUNTIME!r}")
    if CPU_RUNTIME != "onnxruntime" or images.device.type != "cpu":
        return None
    session = _session(backbone)
    if session is None:
        return None
    outputs = session.run(None, {"images": images.detach().to(torch.float32).contiguous().numpy()})
    return [torch.from_numpy(out) for out in outputs]


def runtime_of(backbone: nn.Module) -> str:
    """"onnxruntime" where the backbone's CPU maps come from ONNX Runtime (a session was made),
    else "torch" (with the reason, where an export failed)."""
    if backbone in _FAILED:
        return f"torch ({_FAILED[backbone]})"
    return "onnxruntime" if _SESSIONS.get(backbone) else "torch"
