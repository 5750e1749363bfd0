"""Trainer loop: schedule, stream determinism, exact resume, logs, checkpoints (stand-in task)."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch

from regtool.train.checkpoints import BEST_NAME, LAST_NAME, load_checkpoint
from regtool.train.config import load_config
from regtool.train.stream import StreamDataset, StreamSampler, sample_seed
from regtool.train.trainer import Trainer, lr_factor
from tests._train_standin import NoisyLinearDataset, StandInTask


def standin_config(out, **overrides):
    base = {"max_steps": 4, "log_every": 1, "ckpt_every": 2, "val_every": 0, "num_threads": 1,
            "optim.batch_size": 3, "optim.warmup_steps": 1, "data.num_workers": 0, "plot": False,
            "out": str(out)}
    base.update(overrides)
    return load_config("tiny", [f"{k}={v}" for k, v in base.items()])


def weights(trainer):
    return {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}


def test_lr_factor_warms_up_linearly_then_follows_a_cosine_to_the_floor():
    assert lr_factor(0, 4, 104, 0.0) == pytest.approx(0.25)
    assert lr_factor(3, 4, 104, 0.0) == pytest.approx(1.0)
    assert lr_factor(4, 4, 104, 0.0) == pytest.approx(1.0)
    assert lr_factor(54, 4, 104, 0.0) == pytest.approx(0.5)           # half-way: cos(pi/2)
    assert lr_factor(104, 4, 104, 0.1) == pytest.approx(0.1)
    assert lr_factor(79, 4, 104, 0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.75)))


def test_stream_sampler_ranks_take_disjoint_shards_that_together_form_the_single_process_batch():
    B, W = 3, 2
    single = StreamSampler(B * W, 0, 1, start_step=5)
    ranks = [StreamSampler(B, r, W, start_step=5) for r in range(W)]
    first_single = [i for _, i in zip(range(B * W), iter(single))]
    first_ranks = [[i for _, i in zip(range(B), iter(s))] for s in ranks]
    assert sorted(sum(first_ranks, [])) == first_single
    assert set(first_ranks[0]).isdisjoint(first_ranks[1])
    assert first_single[0] == 5 * B * W


def test_stream_samples_depend_only_on_their_position_not_on_the_global_generator():
    ds = StreamDataset(NoisyLinearDataset(), seed=3)
    torch.manual_seed(0)
    a = ds[17]["x"]
    torch.manual_seed(123)
    torch.randn(10)
    b = ds[17]["x"]
    assert torch.equal(a, b)
    assert not torch.equal(ds[17]["x"], ds[18]["x"])
    assert sample_seed(3, 17) != sample_seed(4, 17)


def test_stream_dataset_walks_a_finite_cache_once_per_epoch():
    class Finite(torch.utils.data.Dataset):
        def __len__(self):
            return 5

        def __getitem__(self, i):
            return i

    ds = StreamDataset(Finite(), seed=0, finite=True)
    assert sorted(ds[i] for i in range(5)) == list(range(5))
    assert sorted(ds[i] for i in range(5, 10)) == list(range(5))


def test_training_reduces_the_loss_of_a_learnable_problem(tmp_path):
    cfg = standin_config(tmp_path, max_steps=60, **{"optim.lr": 1e-2, "log_every": 10})
    trainer = Trainer(cfg, task=StandInTask(dropout=0.0), progress=False)
    trainer.fit()
    with (tmp_path / "train_log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["total"]) < 0.5 * float(rows[0]["total"])


def test_four_straight_steps_equal_two_steps_plus_resume_plus_two(tmp_path):
    straight = Trainer(standin_config(tmp_path / "a"), task=StandInTask(), progress=False)
    straight.fit()
    first = Trainer(standin_config(tmp_path / "b"), task=StandInTask(), progress=False)
    first.fit(stop_at_step=2)                      # an interruption after step 2 of the same schedule
    resumed = Trainer(standin_config(tmp_path / "b"), task=StandInTask(), progress=False)
    resumed.fit(resume=True)
    assert resumed.step_count == 4
    wa, wb = weights(straight), weights(resumed)
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    # the optimizer moments continue identically too
    sa = straight.optimizer.state_dict()["state"]
    sb = resumed.optimizer.state_dict()["state"]
    for k in sa:
        assert torch.equal(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"])
    # the resumed log holds each step once, in order
    with (tmp_path / "b" / "train_log.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]


def test_resume_is_exact_with_worker_processes_as_well(tmp_path):
    over = {"data.num_workers": 2}
    straight = Trainer(standin_config(tmp_path / "a", **over), task=StandInTask(), progress=False)
    straight.fit()
    Trainer(standin_config(tmp_path / "b", **over), task=StandInTask(), progress=False).fit(stop_at_step=2)
    resumed = Trainer(standin_config(tmp_path / "b", **over), task=StandInTask(), progress=False)
    resumed.fit(resume=True)
    for k, v in weights(straight).items():
        assert torch.equal(v, weights(resumed)[k]), k


def test_different_seeds_give_different_weights(tmp_path):
    a = Trainer(standin_config(tmp_path / "a", max_steps=2), task=StandInTask(), progress=False)
    a.fit()
    b = Trainer(standin_config(tmp_path / "b", max_steps=2, **{"data.seed": 1}), task=StandInTask(), progress=False)
    b.fit()
    assert not all(torch.equal(v, weights(b)[k]) for k, v in weights(a).items())


def test_checkpoint_holds_config_weights_optimizer_scheduler_step_and_every_rng(tmp_path):
    trainer = Trainer(standin_config(tmp_path, max_steps=2), task=StandInTask(), progress=False)
    trainer.fit()
    payload = load_checkpoint(tmp_path / LAST_NAME)
    assert payload["step"] == 2
    assert payload["model_config"] == {"kind": "stand-in", "dropout": 0.2}
    assert payload["train_config"]["max_steps"] == 2
    assert payload["scheduler"]["last_epoch"] == 2
    assert set(payload["rng"][0]) >= {"python", "numpy", "torch"}
    assert payload["data"]["samples_per_rank"] == 2 * 3
    for k, v in payload["model"].items():
        assert torch.equal(v, trainer.model.state_dict()[k])


def test_validation_reports_recalls_per_protocol_and_keeps_the_best_checkpoint(tmp_path):
    cfg = standin_config(tmp_path, max_steps=4, val_every=2, plot=True)
    trainer = Trainer(cfg, task=StandInTask(dropout=0.0), progress=False)
    summary = trainer.fit()
    metrics = summary["metrics"]
    for key in ("ar", "ar_mssd", "ar_mspd", "add_s", "view-pairs/ar", "challenging/ar", "loss_total"):
        assert key in metrics
        assert np.isfinite(metrics[key])
    assert 0.0 <= metrics["ar"] <= 1.0
    assert (tmp_path / BEST_NAME).is_file()
    assert summary["best"]["metric"] == "ar"
    with (tmp_path / "val_log.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [2, 4]
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_one_step_serves_training_and_validation(tmp_path):
    trainer = Trainer(standin_config(tmp_path), task=StandInTask(), progress=False)
    batch = trainer.task.collate([trainer.task.train_dataset()[i] for i in range(3)])
    before = weights(trainer)
    val = trainer.step(batch, train=False)
    assert not trainer.model.training
    assert all(torch.equal(v, weights(trainer)[k]) for k, v in before.items())
    assert val.grad_norm is None and trainer.step_count == 0
    train = trainer.step(batch, train=True)
    assert trainer.step_count == 1 and train.grad_norm is not None
    assert not all(torch.equal(v, weights(trainer)[k]) for k, v in before.items())


def test_resuming_with_more_steps_follows_the_longer_cosine_from_the_resumed_step(tmp_path):
    Trainer(standin_config(tmp_path, max_steps=2), task=StandInTask(), progress=False).fit()
    longer = standin_config(tmp_path, max_steps=10)
    resumed = Trainer(longer, task=StandInTask(), progress=False)
    resumed.load(tmp_path / LAST_NAME)
    expected = longer.optim.lr * lr_factor(2, longer.optim.warmup_steps, 10, longer.optim.min_lr_ratio)
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(expected)
    assert resumed.elapsed_before > 0


def test_a_non_finite_loss_skips_the_update_but_keeps_the_schedule(tmp_path):
    trainer = Trainer(standin_config(tmp_path), task=StandInTask(), progress=False)
    batch = trainer.task.collate([trainer.task.train_dataset()[i] for i in range(3)])
    batch["target"][0, 0] = float("nan")
    before = weights(trainer)
    result = trainer.step(batch, train=True)
    assert result.skipped and trainer.step_count == 1 and trainer.scheduler.last_epoch == 1
    assert all(torch.equal(v, weights(trainer)[k]) for k, v in before.items())


def test_resuming_with_a_different_model_config_is_an_input_error(tmp_path):
    from regtool.errors import InputError

    Trainer(standin_config(tmp_path, max_steps=1), task=StandInTask(dropout=0.2), progress=False).fit()
    other = Trainer(standin_config(tmp_path, max_steps=2), task=StandInTask(dropout=0.5), progress=False)
    with pytest.raises(InputError, match="dropout"):
        other.fit(resume=True)


def test_loss_gradient_norms_match_hand_computed_gradients():
    import math

    import torch

    from regtool.train.trainer import loss_gradient_norms

    a = torch.nn.Parameter(torch.tensor([1.0, 2.0]))
    b = torch.nn.Parameter(torch.tensor([3.0]))
    losses = {"match_x": (a ** 2).sum(), "ragc_y": 2 * (a * b).sum(), "stat_acc": torch.tensor(0.5)}
    norms = loss_gradient_norms(losses, {"pa": [a], "pb": [b]},
                                {"match": ["match_x"], "ragc": ["ragc_y"], "ivsp": ["ivsp"]})
    # d/da sum a^2 = 2a = (2, 4); no gradient on b; d/da 2ab = 2b = (6, 6); d/db = 2 sum a = 6
    assert norms["stat_grad_match_pa"] == pytest.approx(math.sqrt(20))
    assert norms["stat_grad_match_pb"] == 0.0
    assert norms["stat_grad_ragc_pa"] == pytest.approx(math.sqrt(72))
    assert norms["stat_grad_ragc_pb"] == pytest.approx(6.0)
    assert not any("ivsp" in k for k in norms)                      # absent losses are skipped
    (losses["match_x"] + losses["ragc_y"]).backward()               # the graph is still there
    assert a.grad is not None


def test_init_weights_starts_a_model_with_cvsi_blocks_from_a_b0_file_and_refuses_one_that_does_not_fit(tmp_path):
    """Both file kinds (training checkpoint, exported weights) load into a larger model; the
    tensors the file lacks are exactly the added CVSI blocks and keep their initialisation."""
    from regtool.errors import InputError
    from regtool.models.config import ModelConfig
    from regtool.models.model import CHECKPOINT_FORMAT, build_model
    from regtool.train.checkpoints import FORMAT, load_initial_weights

    cfg = ModelConfig.preset("tiny").replace(backbone_dim=472, use_ragc=False)
    torch.manual_seed(0)
    b0 = build_model(cfg.replace(use_cvsi=False))
    torch.save({"format": FORMAT, "model": b0.state_dict()}, tmp_path / "train.pt")
    torch.save({"format": CHECKPOINT_FORMAT, "state_dict": b0.state_dict()}, tmp_path / "export.pt")
    for name in ("train.pt", "export.pt"):
        torch.manual_seed(1)
        full = build_model(cfg.replace(use_cvsi=True, cvsi_shared=False))
        before = {k: v.clone() for k, v in full.state_dict().items()}
        missing = load_initial_weights(full, tmp_path / name)
        assert missing and all(k.startswith(("cvsi.blocks_q", "cvsi.blocks_r")) for k in missing)
        after = full.state_dict()
        assert all(torch.equal(after[k], before[k]) for k in missing)
        assert all(torch.equal(after[k], v) for k, v in b0.state_dict().items())

    wider = build_model(cfg.replace(use_cvsi=False, cvsi_dim=cfg.cvsi_dim * 2))
    with pytest.raises(InputError, match="another shape"):
        load_initial_weights(wider, tmp_path / "export.pt")
    with pytest.raises(InputError, match="lacks"):
        load_initial_weights(build_model(cfg.replace(use_cvsi=False)), _saved_with_extra(b0, tmp_path))
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="neither"):
        load_initial_weights(b0, tmp_path / "other.pt")


def _saved_with_extra(model, tmp_path):
    from regtool.models.model import CHECKPOINT_FORMAT

    state = {**model.state_dict(), "extra.weight": torch.zeros(2)}
    torch.save({"format": CHECKPOINT_FORMAT, "state_dict": state}, tmp_path / "extra.pt")
    return tmp_path / "extra.pt"


def test_trainer_with_init_weights_starts_at_step_zero_from_the_file(tmp_path):
    first = Trainer(standin_config(tmp_path / "a", max_steps=2), task=StandInTask(dropout=0.0), progress=False)
    first.fit()
    second = Trainer(standin_config(tmp_path / "b", max_steps=2, init_weights=str(tmp_path / "a" / LAST_NAME)),
                     task=StandInTask(dropout=0.0), progress=False)
    assert second.step_count == 0 and second.initialised_from_scratch == []
    assert all(torch.equal(v, weights(first)[k]) for k, v in weights(second).items())
