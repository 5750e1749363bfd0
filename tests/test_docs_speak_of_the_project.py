"""The package and its docs speak of the project (its versions, commands and results), not of
the history of the work: no numbered work periods, issue numbers or commit hashes. History
belongs to the git log and CHANGELOG.md."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HISTORY = re.compile(r"\bsession[ -]?\d+|\bissue[ -]?#?\d+|\b(?:commit|checkout)(?: of)? [0-9a-f]{7,40}\b",
                     re.IGNORECASE)


def _texts():
    yield ROOT / "README.md"
    yield ROOT / "regtool" / "weights" / "MODEL_CARD.md"
    yield from sorted((ROOT / "regtool").rglob("*.py"))
    yield from sorted((ROOT / "docs").rglob("*.md"))


def test_the_history_pattern_catches_what_it_should():
    for text in ("as session 9 measured", "(issue 16)", "issue #13", "a checkout of 1f5bdf3",
                 "commit 6734dd6abc"):
        assert HISTORY.search(text), text
    for text in ("session seeds", "an issue with the mask", "commit to a pose", "regtool 0.2.0"):
        assert not HISTORY.search(text), text


def test_modules_and_docs_do_not_speak_of_the_work_history():
    found = [f"{path.relative_to(ROOT)}:{n}: {line.strip()}" for path in _texts()
             for n, line in enumerate(path.read_text().splitlines(), 1) if HISTORY.search(line)]
    assert found == []


def test_the_guide_and_the_card_stay_short():
    """README.md is a guide and MODEL_CARD.md a card; the long measurements live in docs/."""
    assert len((ROOT / "README.md").read_text().splitlines()) < 220
    assert len((ROOT / "regtool" / "weights" / "MODEL_CARD.md").read_text().splitlines()) < 160
