"""examples/selection_study.py: the table picks by each rule among the candidates a pool allows."""
import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "selection_study.py"


def _study():
    spec = importlib.util.spec_from_file_location("selection_study", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _candidates(group, ar, fitness, agreement):
    names = ["learned_0", "learned_1", "ppf"]
    zeros = np.zeros(3)
    c = {"names": names, "group": group, "ar": np.array(ar), "fitness": np.array(fitness),
         "coverage": zeros, "agreement": np.array(agreement)}
    c["total"] = c["fitness"] + c["coverage"] + c["agreement"]
    for rel in ("0.01", "0.02", "0.05"):
        c[f"fitness@{rel}"], c[f"coverage@{rel}"] = c["fitness"], zeros
    return c


def test_table_picks_by_rule_within_the_pool():
    study = _study()
    cands = [_candidates("mild", [0.2, 0.6, 1.0], [0.9, 0.5, 0.7], [0.0, 0.9, 0.1]),
             _candidates("mild", [0.0, 0.4, 0.8], [0.1, 0.2, 0.3], [0.0, 0.0, 0.0])]
    rows = {line.split(" | ")[0].strip("| "): line for line in study.table(cands, ["ppf"]).splitlines()}
    assert rows["oracle"].endswith("| 90.0 |")                 # ppf is best in both pairs
    assert rows["fitness@0.03"].endswith("| 50.0 |")           # learned_0 (0.2), then ppf (0.8)
    assert rows["agreement"].endswith("| 30.0 |")              # learned_1 (0.6); ties: the first (0.0)
    rows = {line.split(" | ")[0].strip("| "): line for line in study.table(cands, []).splitlines()}
    assert rows["oracle"].endswith("| 50.0 |")                 # without ppf: learned_1 in both
