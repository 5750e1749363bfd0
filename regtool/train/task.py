"""CvsiTask: the CVSI model, its losses and regtool's synthetic pairs, as the trainer's TrainTask.

Training samples: ``PairSampleDataset`` turns stream sample ``i`` into one pair of the protocol
mix (rendered on the fly, or read from a ``regtool render`` cache) and then into model inputs +
ground truth (``regtool.train.samples.pair_sample``). Training forward: the fine stage starts
from the ground truth perturbed by coarse-size errors (``fine_init_from_gt``) and no pose
hypotheses are computed. Validation forward: the model alone (coarse hypotheses seed the fine
stage), on pairs of VALIDATION objects (``regtool.data.pairs.load_pairs``); a coarse-only model's
validation poses are those of method cvsi (its selection among the candidates, learned only).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from regtool.errors import InputError
from regtool.losses.targets import compute_losses, fine_init_from_gt
from regtool.models.model import build_model, save_checkpoint
from regtool.train.config import TrainConfig
from regtool.train.samples import collate_samples, pair_sample

MAX_SAMPLE_RETRIES = 8


class PairSampleDataset(Dataset):
    """Stream index -> training sample dict. ``draw_pair(index, attempt)`` gives a Pair; a pair
    whose views are unusable (too few points) is replaced by the next attempt."""

    def __init__(self, draw_pair, model_config, finite: bool = False, length: int | None = None):
        self.draw_pair = draw_pair
        self.model_config = model_config
        self.finite = finite
        self._length = length

    def __len__(self) -> int:
        return self._length if self._length is not None else 2**62

    def __getitem__(self, index: int) -> dict:
        last_error = None
        for attempt in range(MAX_SAMPLE_RETRIES):
            try:
                pair = self.draw_pair(int(index), attempt)
                return pair_sample(pair, self.model_config, seed=int(np.random.randint(0, 2**31 - 1)))
            except (InputError, RuntimeError) as exc:      # unusable render: too few points
                last_error = exc
        raise RuntimeError(f"training sample {index}: no usable pair in {MAX_SAMPLE_RETRIES} attempts "
                           f"({last_error})")


class CvsiTask:
    """TrainTask of ``regtool.train.trainer`` for the CVSI registration model."""

    def __init__(self, config: TrainConfig):
        self.config = config
        self.model_config = config.model
        self._val_pairs = None

    # model -----------------------------------------------------------------------------------
    def setup(self) -> None:
        """Build the frozen backbone (memoised per process) before the seeded model build, so
        the initial weights do not depend on whether it was already built."""
        from regtool.models.backbone import get_backbone

        get_backbone(self.model_config.backbone, self.model_config.backbone_weights)

    def build_model(self):
        model = build_model(self.model_config)
        self.model_config = model.config              # backbone_dim filled in
        return model

    def model_config_dict(self) -> dict:
        return self.model_config.to_dict()

    @staticmethod
    def normalised_model_config(values: dict) -> dict:
        """A checkpoint's model config with the fields added since it was written at the values
        that rebuild its model (``ModelConfig.from_dict``), for the resume check."""
        from regtool.models.config import ModelConfig

        return ModelConfig.from_dict(values).to_dict()

    def forward(self, model, batch):
        if model.training:
            cfg = self.model_config
            batch = {**batch, "T_fine_init": fine_init_from_gt(batch, cfg.fine_init_rot_deg, cfg.fine_init_trans_rel)}
            return model(batch, compute_poses=False)
        # a coarse-only model's validation poses come from CVSIRegistrar (predicted_poses)
        return model(batch, compute_poses=model.fine is not None, seed=0)

    def compute_losses(self, outputs, batch):
        return compute_losses(outputs, batch, self.model_config)

    @staticmethod
    def parameter_groups(model) -> dict[str, list]:
        """Gradient diagnostics: the token projection (shared by B0), the CVSI blocks, the decoder."""
        proj = list(model.cvsi.input_proj.parameters())
        if model.cvsi.input_norm is not None:
            proj += list(model.cvsi.input_norm.parameters())
        blocks = list({id(p): p for p in [*model.cvsi.blocks_q.parameters(), *model.cvsi.blocks_r.parameters()]}.values())
        decoder = list(model.coarse.parameters()) + (list(model.fine.parameters()) if model.fine is not None else [])
        return {"proj": proj, "cvsi": blocks, "decoder": decoder}

    @staticmethod
    def loss_groups(losses: dict) -> dict[str, list[str]]:
        """Gradient diagnostics: matching (InfoNCE + overlap), RAGC and IVSP terms of ``losses``."""
        return {"match": [k for k in losses if k.startswith(("match_", "overlap_"))],
                "ragc": [k for k in losses if k.startswith("ragc_")],
                "ivsp": [k for k in losses if k == "ivsp"]}

    def export_model(self, model, path: Path) -> None:
        save_checkpoint(path, model, train_config=self.config.to_dict())

    # data ------------------------------------------------------------------------------------
    def train_dataset(self) -> Dataset:
        from regtool.train.data_source import training_pair_source

        draw_pair, finite, length = training_pair_source(self.config.data)
        return PairSampleDataset(draw_pair, self.model_config, finite=finite, length=length)

    def collate(self, samples):
        return collate_samples(samples)

    def validation_pairs(self) -> list:
        if self._val_pairs is None:
            from regtool.train.data_source import validation_pairs

            self._val_pairs = validation_pairs(self.config.data)
        return self._val_pairs

    def pairs_to_batch(self, pairs):
        samples, valid = [], []
        for i, pair in enumerate(pairs):
            try:
                samples.append(pair_sample(pair, self.model_config, seed=i))
                valid.append(True)
            except InputError:
                valid.append(False)
        if not samples:
            return None
        batch = collate_samples(samples)
        batch["_valid"] = valid
        return batch

    def predicted_poses(self, model, outputs, batch, pairs) -> list:
        """Validation poses as method cvsi gives them (``CVSIRegistrar``, learned only, its default
        selection among the coarse candidates) on the pairs' observations; None where unusable.
        A model with a fine stage gives its forward's pose."""
        if model.fine is not None:
            poses = iter(outputs["T"].detach().double().cpu().numpy())
            return [next(poses) if ok else None for ok in batch["_valid"]]
        from regtool.backends.cvsi import REFINE_TOP, CVSIRegistrar
        from regtool.pipeline.run import select_learned
        from regtool.preprocess import prepare_pair

        registrar = CVSIRegistrar(model, device=str(next(model.parameters()).device))
        poses = []
        for pair, ok in zip(pairs, batch["_valid"]):
            T = None
            if ok:
                try:
                    query, ref = prepare_pair(pair.query, pair.ref)
                    candidates = registrar.forward_many([query], registrar.encode_reference(ref))[0]
                    T = select_learned(candidates, query, ref, refine_top=REFINE_TOP).transformation
                except InputError:
                    pass
            poses.append(T)
        return poses


def export_weights(train_checkpoint: str | Path, out_path: str | Path) -> Path:
    """A training checkpoint (e.g. ckpt_best.pt) -> an inference checkpoint of
    ``regtool.models.model`` (config + weights only, what ``regtool/weights/`` ships)."""
    from regtool.models.config import ModelConfig
    from regtool.train.checkpoints import load_checkpoint

    payload = load_checkpoint(train_checkpoint)
    model = build_model(ModelConfig.from_dict(payload["model_config"]))
    model.load_state_dict(payload["model"])
    return save_checkpoint(out_path, model, step=payload["step"], metrics=payload.get("metrics") or {},
                           train_config=payload["train_config"])

