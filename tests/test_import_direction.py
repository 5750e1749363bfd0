"""The data and eval modules import one way: bop.py and report.py never import pairs.py and
bench.py (their shared records live in pair_types.py and records.py)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "regtool"


def _imported_modules(path: Path) -> set[str]:
    """Every module named by an import statement anywhere in the file (lazy imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


@pytest.mark.parametrize("module,forbidden", [
    ("data/bop.py", "regtool.data.pairs"),
    ("data/real.py", "regtool.data.pairs"),
    ("data/pair_types.py", "regtool.data.pairs"),
    ("eval/report.py", "regtool.eval.bench"),
    ("eval/records.py", "regtool.eval.bench"),
])
def test_module_does_not_import_the_module_that_imports_it(module, forbidden):
    assert forbidden not in _imported_modules(ROOT / module)


def test_moved_names_stay_importable_from_their_old_modules():
    from regtool.data.pairs import PROTOCOLS, Pair, get_protocol, mesh_file  # noqa: F401
    from regtool.eval.bench import CANDIDATE_DIR, gallery_candidates, is_success  # noqa: F401
