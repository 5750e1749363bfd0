"""`regtool train` end to end with the real CVSI model and on-the-fly synthetic pairs (tiny config)."""
from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys

import pytest
import torch

from regtool.models.model import load_checkpoint as load_model_checkpoint
from regtool.train.checkpoints import LAST_NAME, load_checkpoint
from regtool.train.config import load_config
from regtool.train.trainer import Trainer


def run_cli(args, cwd, launcher=None, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = (launcher or [sys.executable, "-m", "regtool"]) + ["train", *args]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_python_m_regtool_train_tiny_runs_and_writes_checkpoint_logs_plot_and_weights(tmp_path):
    out = tmp_path / "run"
    proc = run_cli(["--config", "tiny", "--max-steps", "3", "--out", str(out), "--no-progress"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    payload = load_checkpoint(out / LAST_NAME)
    assert payload["step"] == 3
    with (out / "train_log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert all(float(r["total"]) == float(r["total"]) for r in rows)       # finite, not NaN
    assert (out / "curves.png").stat().st_size > 1000
    with (out / "val_log.csv").open() as f:                               # validated at the last step
        val = list(csv.DictReader(f))
    assert [int(r["step"]) for r in val] == [3]
    for key in ("ar", "ar_mssd", "ar_mspd", "add_s", "view-pairs/ar", "challenging/ar"):
        assert 0.0 <= float(val[0][key]) <= 1.0
    model = load_model_checkpoint(out / "model_final.pt")                  # rebuilds from its config
    assert model.config.n_coarse == payload["model_config"]["n_coarse"]
    for k, v in model.state_dict().items():
        assert torch.equal(v, payload["model"][k])
    exported = tmp_path / "weights.pt"
    proc = run_cli(["--export-weights", str(out / LAST_NAME), str(exported)], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for k, v in load_model_checkpoint(exported).state_dict().items():
        assert torch.equal(v, payload["model"][k])


def test_real_task_resumes_exactly(tmp_path):
    def config(out):
        return load_config("tiny", [f"out={out}", "max_steps=4", "ckpt_every=2", "plot=false", "val_every=0"])

    straight = Trainer(config(tmp_path / "a"), progress=False)
    straight.fit()
    Trainer(config(tmp_path / "b"), progress=False).fit(stop_at_step=2)
    resumed = Trainer(config(tmp_path / "b"), progress=False)
    resumed.fit(resume=True)
    for k, v in straight.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k


@pytest.mark.slow
def test_torchrun_two_cpu_processes_train_tiny(tmp_path):
    torchrun = shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun is not on PATH")
    out = tmp_path / "ddp"
    proc = run_cli(["--config", "tiny", "--max-steps", "5", "--out", str(out), "--no-progress"], cwd=tmp_path,
                   launcher=[torchrun, "--nproc_per_node", "2", "-m", "regtool"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    payload = load_checkpoint(out / LAST_NAME)
    assert payload["step"] == 5 and len(payload["rng"]) == 2
    assert payload["data"]["world_size"] == 2


def test_training_reads_a_rendered_pair_set_instead_of_rendering_on_the_fly(tmp_path):
    cache = tmp_path / "cache"
    proc = subprocess.run([sys.executable, "-m", "regtool", "render", "--out", str(cache), "--pairs", "3",
                           "--protocol", "mild", "--split", "train", "--objects", "2", "--width", "160",
                           "--height", "120"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = load_config("tiny", [f"out={tmp_path / 'run'}", "max_steps=2", "val_every=0", "plot=false",
                               f"data.source={cache}"])
    trainer = Trainer(cfg, progress=False)
    assert len(trainer.task.train_dataset()) == 3
    assert trainer.fit()["step"] == 2


@pytest.mark.parametrize("source", ["on-the-fly", "view-cache"])
def test_training_sources_give_the_same_pair_for_the_same_stream_position(source):
    from regtool.train.data_source import training_pair_source

    cfg = load_config("tiny", [f"data.source={source}", "data.n_train_objects=2"]).data
    a = training_pair_source(cfg)[0](5, 0)
    b = training_pair_source(cfg)[0](5, 0)          # a fresh source, as in another worker or run
    c = training_pair_source(cfg)[0](6, 0)
    assert a.protocol in cfg.protocol_mix
    assert (a.T_query_m2c == b.T_query_m2c).all() and (a.query.depth == b.query.depth).all()
    assert not (a.T_query_m2c == c.T_query_m2c).all()
