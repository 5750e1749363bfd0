"""The shipped cvsi weights by name (torch-free: the API resolves a name's verifier without
loading the model). Each name is a checkpoint and the verifier fitted on that model's candidates,
both files in ``regtool/weights/``. A checkpoint PATH uses the shipped verifier unless the caller
passes its own (``register(..., weights=PATH, verifier=JSON)``)."""
from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
# name -> (checkpoint, verifier). b0: CVSI, RAGC and IVSP off, the default.
NAMED_WEIGHTS = {"b0": ("cvsi_default.pt", "verifier.json")}
# Names that shipped once and no longer do -> why, and how to get the model anyway (InputError).
WITHDRAWN_WEIGHTS = {
    "full": ("weights: 'full' (the paper's model: CVSI with one block stack per direction, RAGC, IVSP) "
             "no longer ships: on real queries (a real frame against a reference rendered from the "
             "object's mesh) its learned poses are wrong where b0's are right (as the default 0.27 / 0.50 AR_BOP "
             "against b0's 0.73 / 0.87 on real LM-O / YCB-Video queries; learned-only 64.4 against "
             "72.8 AR on the 36 of data_samples/real), so it fails the rule that shipped weights "
             "score within 0.05 AR_BOP of the default on real queries "
             "(docs/design/full_model_real_depth.md). For research, export it from the repository's "
             "trainer checkpoint and pass its own verifier: `regtool train --export-weights "
             "training_checkpoints/full_B3_sep_l01_ckpt_last.pt full.pt`, then "
             "register(..., weights='full.pt', "
             "verifier='training_checkpoints/full_B3_sep_l01_verifier.json')"),
}
DEFAULT_WEIGHTS_NAME = "b0"
DEFAULT_WEIGHTS = WEIGHTS_DIR / NAMED_WEIGHTS[DEFAULT_WEIGHTS_NAME][0]


def named_verifier(weights) -> str | None:
    """The verifier file of a NAMED_WEIGHTS name (None for anything else: the shipped one)."""
    if isinstance(weights, str) and weights in NAMED_WEIGHTS:
        return str(WEIGHTS_DIR / NAMED_WEIGHTS[weights][1])
    return None
