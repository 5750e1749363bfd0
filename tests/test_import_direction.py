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


# The layers of DESIGN.md's layout, bottom first: a module imports (at its top or inside a
# function) only from its own layer or lower ones.
LAYERS = [
    ("regtool.errors", "regtool.result", "regtool.geometry", "regtool._version", "regtool._o3d", "regtool._threads",
     "regtool.scales"),
    ("regtool.observation", "regtool.preprocess", "regtool.masks", "regtool.reference"),
    ("regtool.models", "regtool.verify", "regtool.refine", "regtool.losses"),
    ("regtool.backends",),
    ("regtool.pipeline",),
    ("regtool.api",),
    ("regtool.eval", "regtool.train", "regtool.data", "regtool.viz", "regtool.cli", "regtool.cli_register",
     "regtool.demo", "regtool.__main__"),
]
# The package itself (regtool/__init__.py) sits on the top layer by its exact name only: as a
# prefix in LAYERS it would give every regtool.* module a layer, and a new module of no listed
# package could not trip the "not in a layer" assert.
PACKAGE = "regtool"


def _layer(module: str) -> int | None:
    """The layer of a dotted module name (its longest matching prefix in LAYERS; the bare package
    name is the top layer), None if unlisted."""
    if module == PACKAGE:
        return len(LAYERS) - 1
    best = None
    for i, group in enumerate(LAYERS):
        for prefix in group:
            if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > best[1]):
                best = (i, len(prefix))
    return None if best is None else best[0]


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield name, path


def _regtool_imports(path: Path) -> set[str]:
    return {n for n in _imported_modules(path) if n == "regtool" or n.startswith("regtool.")}


def test_a_module_of_no_listed_package_has_no_layer():
    """What makes the "not in a layer" assert below able to trip: only listed prefixes match."""
    assert _layer("regtool") == len(LAYERS) - 1
    assert _layer("regtool.geometry.se3") == 0 and _layer("regtool.backends.fpfh") == 3
    assert _layer("regtool.api") == 5 and _layer("regtool.apis") is None
    for unlisted in ("regtool.new_module", "regtool.tools.helper", "regtool_extra", "numpy"):
        assert _layer(unlisted) is None, unlisted


def test_every_module_imports_only_its_own_layer_or_lower_ones():
    unlisted, upward = [], []
    for name, path in _modules():
        mine = _layer(name)
        if mine is None:
            unlisted.append(name)
            continue
        for imported in _regtool_imports(path):
            theirs = _layer(imported)
            if theirs is not None and theirs > mine:
                upward.append(f"{name} imports {imported}")
    assert unlisted == [], "modules in no layer of LAYERS: add each to the layer DESIGN.md gives it"
    assert upward == []


def test_no_two_modules_import_each_other():
    graph = {name: {i for i in _regtool_imports(path)} for name, path in _modules()}
    circles = sorted({tuple(sorted((a, b))) for a, deps in graph.items() for b in deps
                      if b in graph and b != a and a in graph[b]})
    assert circles == []


def test_no_module_of_the_package_is_over_450_lines():
    long = {name: n for name, path in _modules() if (n := len(path.read_text().splitlines())) > 450}
    assert long == {}
