"""What the benchmark runner (``bench.py``) and the report (``report.py``) both read off a record:
success, the gallery's failure sample and where its images go. Both import this module, so the
report never imports the runner (the runner imports the report to merge)."""
from __future__ import annotations

import hashlib
from pathlib import Path

SUCCESS_MSSD_FRACTION = 0.1          # success for confidence AUROC: MSSD < 0.1 x diameter
CANDIDATE_DIR = Path("gallery") / "candidates"


def is_success(record: dict) -> bool:
    """MSSD below 0.1 x diameter (the success used for confidence quality)."""
    e = record.get("errors") or {}
    return e.get("mssd") is not None and e["mssd"] < SUCCESS_MSSD_FRACTION * record["diameter"]


def gallery_rank(record: dict) -> str:
    """Deterministic pseudo-random order of failures (a sample that any shard split reproduces)."""
    return hashlib.sha1(record["key"].encode()).hexdigest()


def gallery_candidates(records: list[dict], method: str, size: int) -> list[dict]:
    """Up to ``size`` failed records of ``method`` that have a pose to draw, in gallery order."""
    failed = [r for r in records if r["method"] == method and r.get("T_est") is not None
              and not is_success(r)]
    return sorted(failed, key=gallery_rank)[:size]
