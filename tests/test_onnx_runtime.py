"""The backbone's stage maps through ONNX Runtime on the CPU (regtool.models.onnx_runtime)."""
import os
import subprocess
import sys
import threading

import pytest
import torch

import regtool.models.onnx_runtime as onnx_runtime
from regtool.models.backbone import build_backbone


@pytest.fixture()
def backbone(monkeypatch):
    """A fresh backbone (no session made yet) with ONNX Runtime switched on."""
    monkeypatch.setattr(onnx_runtime, "CPU_RUNTIME", "onnxruntime")
    torch.set_num_threads(1)
    return build_backbone("efficientnet_lite0")


def _torch_maps(net, images):
    with torch.no_grad():
        return net.stage_features((images - net.mean) / net.std)


def _relative_error(maps, expected) -> float:
    return max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(maps, expected))


def test_onnx_runtime_gives_the_torch_maps_for_any_batch_and_crop_size(backbone):
    images = torch.rand(2, 3, 160, 224, generator=torch.Generator().manual_seed(0))
    maps = backbone.stage_maps(images)
    assert onnx_runtime.runtime_of(backbone) == "onnxruntime"
    assert [tuple(m.shape) for m in maps] == [(2, 40, 20, 28), (2, 112, 10, 14), (2, 320, 5, 7)]
    assert _relative_error(maps, _torch_maps(backbone, images)) < 1e-4
    square = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    assert _relative_error(backbone.stage_maps(square), _torch_maps(backbone, square)) < 1e-4


def test_the_torch_switch_runs_the_torch_module_itself(backbone, monkeypatch):
    monkeypatch.setattr(onnx_runtime, "CPU_RUNTIME", "torch")     # the default
    images = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(2))
    for got, expected in zip(backbone.stage_maps(images), _torch_maps(backbone, images)):
        assert torch.equal(got, expected)
    assert onnx_runtime.runtime_of(backbone) == "torch"


def test_a_failed_export_warns_once_and_the_torch_path_runs(backbone, monkeypatch):
    def no_exporter(net, threads):
        raise ModuleNotFoundError("No module named 'onnx'")

    monkeypatch.setattr(onnx_runtime, "_export", no_exporter)
    images = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(3))
    with pytest.warns(RuntimeWarning, match="runs on torch.*No module named 'onnx'"):
        maps = backbone.stage_maps(images)
    for got, expected in zip(maps, _torch_maps(backbone, images)):
        assert torch.equal(got, expected)
    assert onnx_runtime.runtime_of(backbone).startswith("torch (ModuleNotFoundError")


def test_weights_changed_in_place_get_a_new_graph(backbone):
    images = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(4))
    before = backbone.stage_maps(images)
    with torch.no_grad():
        backbone.net.conv_stem.weight.mul_(0.5)
    after = backbone.stage_maps(images)
    assert _relative_error(after, _torch_maps(backbone, images)) < 1e-4
    assert not torch.allclose(before[0], after[0])


def test_first_use_from_two_threads_at_once_exports_safely(backbone):
    images = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(5))
    results, errors = [None, None], []

    def run(i):
        try:
            results[i] = backbone.stage_maps(images)
        except Exception as exc:        # the test reports it below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_an_unknown_runtime_name_is_an_input_error(backbone, monkeypatch):
    from regtool.errors import InputError

    monkeypatch.setattr(onnx_runtime, "CPU_RUNTIME", "tensorrt")
    with pytest.raises(InputError, match="REGTOOL_CPU_RUNTIME.*tensorrt"):
        backbone.stage_maps(torch.rand(1, 3, 224, 224))


def test_the_default_is_torch_unless_the_environment_says_otherwise():
    code = "import regtool.models.onnx_runtime as o; print(o.CPU_RUNTIME)"
    unset = {k: v for k, v in os.environ.items() if k != "REGTOOL_CPU_RUNTIME"}
    for env, expected in ((unset, "torch"), ({**unset, "REGTOOL_CPU_RUNTIME": "onnxruntime"}, "onnxruntime")):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        assert out.stdout.strip() == expected
