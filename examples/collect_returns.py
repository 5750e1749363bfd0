"""Record what the default ``regtool.register(query, ref)`` RETURNS on pair folders: per pair the
returned pose's verifier terms (every term, the extended ones and its consensus terms included),
the confidence ``--keep`` gives it and its error, one JSON line each; resumes where it stopped.

    python examples/collect_returns.py --out R.jsonl --data D/train_rr D/tune_rr ... [--keep V.json] [--seed S]

``--data``: folders ``regtool.data.pairs.load_pairs`` reads (``regtool render`` output, a real
frame folder, a real-reference pair list); each line's ``set`` is the folder's name; ``--seed``
the method seed (the pairs stay those of seed 0, as ``regtool bench --seeds``). ``--keep``: the
verifier whose poses are recorded (default: the shipped one). The calls run with a recording
verifier made from it: its selection, and as its ``early_stop`` block its confidence, map and
consensus (so the same poses), with a consensus scorer of weight 0 on every term (so the pick's
extended terms are computed). Inference sees the two views only; the ground truth gives
``mssd_d`` (MSSD / diameter, symmetry-aware) after the call. ``examples/refit_confidence.py
--returns`` fits a confidence on these lines.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import regtool
from regtool.data.pairs import load_pairs
from regtool.eval.metrics import mssd
from regtool.verify import TERM_NAMES, Verifier
from regtool.verify.scoring import DEFAULT_VERIFIER


def recording_verifier(keep: dict) -> dict:
    """A verifier JSON's content -> the recording verifier of the module docstring (same poses)."""
    early_stop = keep.get("early_stop") or {k: keep[k] for k in ("confidence", "calibration", "consensus") if k in keep}
    n = len(TERM_NAMES)
    every_term = {"kind": "linear", "features": list(TERM_NAMES), "mean": [0.0] * n, "std": [1.0] * n,
                  "weights": [0.0] * n, "bias": 0.0}
    return {**keep, "early_stop": early_stop,
            "consensus": {"scorer": every_term, "calibration": {"x": [0.0, 1.0], "y": [0.5, 0.5]}}}


def returned_record(pair, set_name: str, seed: int, recording: str, keep: Verifier) -> dict:
    """One pair -> the record of the default's returned pose (module docstring); ``recording``:
    the recording verifier's path."""
    res = regtool.register(pair.query, pair.ref, seed=seed, verifier=recording)
    error = mssd(res.transformation @ pair.T_query_m2c, pair.T_ref_m2c, pair.model_points, pair.symmetries)
    terms = {k: float(v) for k, v in res.info["verification"].items() if k not in ("consensus_score", "score")}
    return {"set": set_name, "pair_id": pair.pair_id, "group": pair.protocol, "rotation_deg": float(pair.rotation_deg),
            "mssd_d": float(error / pair.diameter), "confidence": keep.probability_in_set(terms, terms),
            "selected": res.info.get("selected"), "seed": seed, "terms": terms}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="JSON-lines file, appended to")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--keep", default=str(DEFAULT_VERIFIER), help="the verifier whose poses are recorded")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    keep_data = json.loads(Path(a.keep).read_text())
    keep = Verifier.load(a.keep)
    out = Path(a.out)
    done = set()
    if out.exists():
        done = {(r["set"], r["pair_id"], r["seed"]) for r in map(json.loads, out.read_text().splitlines())}
    with tempfile.TemporaryDirectory() as folder, out.open("a") as f:
        recording = Path(folder) / "recording_verifier.json"
        recording.write_text(json.dumps(recording_verifier(keep_data)))
        for data in a.data:
            name = Path(data).name
            for pair in load_pairs(data):
                if (name, pair.pair_id, a.seed) not in done:
                    f.write(json.dumps(returned_record(pair, name, a.seed, str(recording), keep)) + "\n")
                    f.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
