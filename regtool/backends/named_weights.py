"""The shipped cvsi weights by name (torch-free: the API resolves a name's verifier without
loading the model). Each name is a checkpoint and the verifier fitted on that model's candidates,
both files in ``regtool/weights/``."""
from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
# name -> (checkpoint, verifier). b0: CVSI, RAGC and IVSP off, the default; full: the paper's model
# (CVSI with one block stack per direction, RAGC, IVSP at lambda 0.1), 9000 steps, not non-inferior
# to b0 on challenging pairs (MODEL_CARD.md).
NAMED_WEIGHTS = {"b0": ("cvsi_default.pt", "verifier.json"), "full": ("cvsi_full.pt", "verifier_full.json")}
DEFAULT_WEIGHTS_NAME = "b0"
DEFAULT_WEIGHTS = WEIGHTS_DIR / NAMED_WEIGHTS[DEFAULT_WEIGHTS_NAME][0]


def named_verifier(weights) -> str | None:
    """The verifier file of a NAMED_WEIGHTS name (None for anything else: the shipped one)."""
    if isinstance(weights, str) and weights in NAMED_WEIGHTS:
        return str(WEIGHTS_DIR / NAMED_WEIGHTS[weights][1])
    return None
