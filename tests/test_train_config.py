"""TrainConfig: named configs, YAML files with a base, dotted overrides, validation, round trips."""
from __future__ import annotations

import argparse

import pytest

from regtool.errors import InputError
from regtool.models.config import ModelConfig
from regtool.train import cli
from regtool.train.config import TrainConfig, config_names, load_config, named_config


def test_named_configs_tiny_and_default_exist_and_nest_the_model_presets():
    assert {"tiny", "default"} <= set(config_names())
    tiny, default = named_config("tiny"), named_config("default")
    assert tiny.model == ModelConfig.preset("tiny")
    # default = the CPU-sized run behind the shipped weights (coarse stage only, dim 64)
    from regtool.train.config import SHIPPED_MODEL_CHANGES

    assert default.model == ModelConfig.preset("default").replace(**SHIPPED_MODEL_CHANGES)
    assert default.model.use_fine is False and default.model.dim == 64
    assert tiny.max_steps < default.max_steps
    assert default.optim.lr == pytest.approx(5e-4)
    assert default.model.lambda_ragc == 1.0 and default.model.lambda_ivsp == 1.0


def test_dotted_overrides_are_typed_by_the_field():
    cfg = load_config("tiny", ["optim.lr=1e-4", "model.dim=64", "data.num_workers=3", "amp=bf16",
                               "data.val_protocols=challenging", "optim.betas=[0.8, 0.99]"])
    assert cfg.optim.lr == 1e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.model.dim == 64 and cfg.data.num_workers == 3 and cfg.amp == "bf16"
    assert cfg.data.val_protocols == ["challenging"]
    assert cfg.optim.betas == (0.8, 0.99)


@pytest.mark.parametrize("override", ["optim.lr_typo=1", "nosuch.x=1", "max_steps=abc", "amp=fp8",
                                      "optim.batch_size=0", "device=tpu", "noequals"])
def test_bad_overrides_raise_input_errors_naming_the_field(override):
    with pytest.raises(InputError) as info:
        load_config("tiny", [override])
    assert override.split("=")[0].split(".")[-1] in str(info.value) or "override" in str(info.value)


def test_yaml_file_overrides_its_base_config_and_keeps_the_rest(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text("base: tiny\nmax_steps: 7\noptim:\n  lr: 0.001\ndata:\n  protocol_mix: {challenging: 1.0}\n")
    cfg = load_config(str(path), ["optim.batch_size=5"])
    tiny = named_config("tiny")
    assert cfg.max_steps == 7 and cfg.optim.lr == 0.001 and cfg.optim.batch_size == 5
    assert cfg.data.protocol_mix == {"challenging": 1.0}        # replaced, not merged
    assert cfg.model == tiny.model and cfg.optim.warmup_steps == tiny.optim.warmup_steps


def test_unknown_config_name_or_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="named config"):
        load_config("huge")
    with pytest.raises(InputError):
        load_config(str(tmp_path / "missing.yaml"))


def test_config_round_trips_through_dict_and_yaml(tmp_path):
    cfg = load_config("default", ["optim.lr=2e-4"])
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    path = tmp_path / "dump.yaml"
    path.write_text(cfg.to_yaml())
    assert load_config(str(path)) == cfg


def test_cli_flags_win_over_config_and_overrides():
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--config", "tiny", "--max-steps", "5", "--out", "somewhere",
                              "--lr", "0.01", "optim.lr=0.5", "--set", "data.seed=9"])
    cfg = cli.config_from_args(args)
    assert cfg.max_steps == 5 and cfg.out == "somewhere"
    assert cfg.optim.lr == 0.01 and cfg.data.seed == 9
