"""Method seeds repeated on the same pairs: ``regtool bench --seeds 0,1,2``.

The pairs are fixed by ``--seed`` (the protocol seed); each method seed S registers every pair
again with ``seed=S`` into its own report ``OUT/seed_S/``. ``OUT/seeds.md`` and
``OUT/seeds.json`` give, per method, the AR over all pairs for each seed, their mean and their
spread (max - min over seeds): a method whose spread is large has a fragile hypothesis choice.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from regtool.errors import InputError


def parse_seeds(text: str) -> list[int]:
    """"0,1,2" -> [0, 1, 2] (distinct integers)."""
    try:
        seeds = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError as exc:
        raise InputError(f"--seeds: expected comma-separated integers, e.g. 0,1,2, got {text!r}") from exc
    if not seeds or len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds: expected distinct integers, got {text!r}")
    return seeds


def run_seeds(data, spec, out_dir, seeds: list[int], progress: bool = True, overwrite: bool = False) -> Path:
    """One bench report per method seed under out_dir/seed_S, then the seed summary; -> out_dir."""
    from regtool.eval.bench import run_bench

    out_dir = Path(out_dir)
    for seed in seeds:
        run_bench(data, replace(spec, method_seed=int(seed)), out_dir / f"seed_{seed}", progress=progress,
                  overwrite=overwrite)
    write_seed_summary(out_dir, seeds)
    return out_dir


def seed_summary(out_dir, seeds: list[int]) -> dict:
    """{method: {"AR": [per seed], "mean", "spread", "AR_MSSD_MSPD": [per seed], "mean_mssd_mspd",
    "spread_mssd_mspd"}} from the seed reports' summary.json (AR over all pairs)."""
    rows: dict = {}
    for seed in seeds:
        summary = json.loads((Path(out_dir) / f"seed_{seed}" / "summary.json").read_text())
        for method, acc in summary["accuracy"].items():
            row = rows.setdefault(method, {"AR": [], "AR_MSSD_MSPD": []})
            row["AR"].append(float(acc["all"]["AR"]))
            row["AR_MSSD_MSPD"].append(0.5 * (acc["all"]["AR_MSSD"] + acc["all"]["AR_MSPD"]))
    for row in rows.values():
        for key, mean, spread in (("AR", "mean", "spread"), ("AR_MSSD_MSPD", "mean_mssd_mspd", "spread_mssd_mspd")):
            values = np.asarray(row[key])
            row[mean], row[spread] = float(values.mean()), float(values.max() - values.min())
    return rows


def write_seed_summary(out_dir, seeds: list[int]) -> Path:
    """out_dir/seeds.json and seeds.md (a table: method, AR per seed, mean, spread); -> the .md path."""
    out_dir = Path(out_dir)
    rows = seed_summary(out_dir, seeds)
    (out_dir / "seeds.json").write_text(json.dumps({"seeds": seeds, "methods": rows}, indent=1))
    head = " | ".join(f"seed {s}" for s in seeds)
    lines = [f"# Method seeds {', '.join(map(str, seeds))} on the same pairs", "",
             "AR_BOP over all pairs (%) per method seed; spread = max - min over the seeds; "
             "(AR_MSSD+AR_MSPD)/2 beside it.", "",
             f"| method | {head} | mean | spread | (MSSD+MSPD)/2 mean | spread |",
             "|---|" + "---|" * (len(seeds) + 4)]
    for method, row in rows.items():
        per_seed = " | ".join(f"{100 * v:.1f}" for v in row["AR"])
        lines.append(f"| {method} | {per_seed} | {100 * row['mean']:.1f} | {100 * row['spread']:.1f} | "
                     f"{100 * row['mean_mssd_mspd']:.1f} | {100 * row['spread_mssd_mspd']:.1f} |")
    path = out_dir / "seeds.md"
    path.write_text("\n".join(lines) + "\n")
    return path
