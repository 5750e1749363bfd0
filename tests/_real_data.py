"""Where the tests find the real YCB-Video frames: the repository's ``data_samples/real/`` first,
then a ``shared/real/`` folder beside the checkout (this project's own machines have one).

A frame found in neither place skips its test with the reason, except under
``REGTOOL_REQUIRE_REAL_DATA=1`` (set by ``.ci/run``), where the skip becomes a failure: CI must
never pass by skipping the real-data tests."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SEARCH = (REPO / "data_samples" / "real", REPO.parent / "shared" / "real")
REQUIRE_ENV = "REGTOOL_REQUIRE_REAL_DATA"


def real_data(name: str) -> Path:
    """The folder ``name`` (e.g. "ycbv_000629", "ycbv_pairs") of the real data; skip (or fail under
    REGTOOL_REQUIRE_REAL_DATA=1) when no search folder holds it."""
    for root in SEARCH:
        folder = root / name
        if (folder / "scene.json").is_file() or (folder / "pairs.json").is_file():
            return folder
    reason = f"the real data folder {name!r} is in none of {[str(p) for p in SEARCH]}"
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(reason + f" ({REQUIRE_ENV}=1)")
    pytest.skip(reason)
