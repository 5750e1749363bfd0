"""ModelConfig round trips and checkpoints that rebuild the model alone."""
import pytest
import torch

from regtool.errors import InputError
from regtool.models.config import ModelConfig
from regtool.models.model import build_model, load_checkpoint, save_checkpoint
from tests._model_fixtures import one_thread, synthetic_pair_batch  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_config_round_trips_through_a_dict_and_rejects_unknown_fields():
    cfg = ModelConfig.preset("tiny").replace(cvsi_shared=False, use_ragc=False, decoder_depth=4)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InputError, match="unknown field"):
        ModelConfig.from_dict({**cfg.to_dict(), "not_a_field": 1})
    with pytest.raises(InputError):
        ModelConfig(dim=30, heads=4)


def test_checkpoint_rebuilds_the_same_model_and_outputs(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny").replace(cvsi_shared=False, fine_decoder_depth=2)
    model = build_model(cfg).eval()
    path = save_checkpoint(tmp_path / "m.pt", model, step=7)
    loaded, payload = load_checkpoint(path, return_payload=True)
    assert payload["step"] == 7
    assert loaded.config == model.config and loaded.config.backbone_dim == 472
    assert not loaded.config.cvsi_shared and len(loaded.fine.blocks) == 2
    batch = synthetic_pair_batch(cfg)
    with torch.inference_mode():
        a, b = model(batch), loaded(batch)
    assert torch.equal(a["T"], b["T"]) and torch.equal(a["coarse"][-1]["logits"], b["coarse"][-1]["logits"])


def test_checkpoint_state_holds_no_backbone_weights(tmp_path):
    model = build_model("tiny")
    assert not any(k.startswith(("backbone", "_backbone")) for k in model.state_dict())


def test_loading_a_missing_or_foreign_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a regtool CVSI checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


@pytest.mark.parametrize("switches", [dict(use_cvsi=False), dict(cvsi_blocks=0), dict(use_fine=False),
                                      dict(use_ragc=False, use_ivsp=False), dict(coarse_knn=16),
                                      dict(use_overlap_in_correlation=False)])
def test_ablation_switches_build_and_run(switches):
    from regtool.losses import compute_losses

    cfg = ModelConfig.preset("tiny").replace(**switches)
    model = build_model(cfg)
    batch = synthetic_pair_batch(cfg)
    out = model(batch)
    losses = compute_losses(out, batch, cfg)
    assert torch.isfinite(losses["total"]) and out["T"].shape == (1, 4, 4)
    assert ("fine" in out) == cfg.use_fine
    assert ("ragc_coarse" in losses) == cfg.use_ragc
    assert ("ivsp" in losses) == (cfg.use_ivsp and cfg.use_cvsi and cfg.cvsi_blocks > 0)


class _RunsCode:
    """A pickle payload that would run a command when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import pathlib
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def test_checkpoints_load_as_data_and_a_malicious_pickle_is_refused(tmp_path):
    import numpy as np
    import pytest

    from regtool.errors import InputError
    from regtool.models.model import CHECKPOINT_FORMAT, load_checkpoint
    from regtool.train.checkpoints import FORMAT, load_checkpoint as load_train_checkpoint

    marker = tmp_path / "pwned"
    for name, fmt, loader in (("w.pt", CHECKPOINT_FORMAT, load_checkpoint), ("t.pt", FORMAT, load_train_checkpoint)):
        path = tmp_path / name
        torch.save({"format": fmt, "config": {}, "state_dict": {}, "evil": _RunsCode(marker)}, path)
        with pytest.raises(InputError, match="weights_only"):
            loader(path)
        assert not marker.exists()
    # numpy arrays (the RNG state of training checkpoints) still load
    path = tmp_path / "rng.pt"
    torch.save({"format": FORMAT, "version": 1, "rng": [{"numpy": np.random.get_state()}]}, path)
    state = load_train_checkpoint(path)["rng"][0]["numpy"]
    assert np.array_equal(state[1], np.random.get_state()[1])
