"""Every field of a user-facing options dataclass (each built-in backend's ``Options`` and the
dataclasses it extends, ``PreprocessOptions``, ``RefineOptions``, ``BenchSpec``, the training
configs) is described in the class docstring's Google-style ``Attributes:`` section, the text
the docs site renders; a trailing ``#`` comment on a field is invisible there."""
import dataclasses
import inspect
import io
import re
import textwrap
import tokenize

import pytest

from regtool.backends import registry
from regtool.eval.bench import BenchSpec
from regtool.preprocess import PreprocessOptions
from regtool.refine.icp import RefineOptions
from regtool.train.config import DataConfig, OptimConfig, TrainConfig

ENTRY = re.compile(r"(\w+)(?: \([^)]*\))?:(?:\s|$)")


def attribute_entries(doc: str | None) -> set[str]:
    """The names of the entries (``name:`` or ``name (type):``) of a docstring's Attributes section."""
    lines = inspect.cleandoc(doc or "").splitlines()
    indent = lambda line: len(line) - len(line.lstrip())  # noqa: E731
    for i, line in enumerate(lines):
        if line.strip() == "Attributes:":
            body = []
            for rest in lines[i + 1:]:
                if rest.strip() and indent(rest) <= indent(line):
                    break
                body.append(rest)
            entry_indent = min((indent(b) for b in body if b.strip()), default=0)
            return {m.group(1) for b in body
                    if b.strip() and indent(b) == entry_indent and (m := ENTRY.match(b.lstrip()))}
    return set()


def own_fields(cls) -> list[str]:
    """The dataclass fields ``cls`` itself declares (inherited ones are its bases' to describe)."""
    declared = vars(cls).get("__annotations__", {})
    return [f.name for f in dataclasses.fields(cls) if f.name in declared]


def options_classes():
    classes = [PreprocessOptions, RefineOptions, BenchSpec, TrainConfig, DataConfig, OptimConfig]
    for name in registry.available_backends():
        backend = registry.get_backend_class(name)
        if not backend.__module__.startswith("regtool."):   # one a test registered
            continue
        classes += [c for c in backend.Options.__mro__ if dataclasses.is_dataclass(c) and own_fields(c)]
    return list(dict.fromkeys(classes))


def commented_fields(cls) -> list[str]:
    """Fields of ``cls`` whose declaration line carries a trailing ``#`` comment."""
    source = textwrap.dedent(inspect.getsource(cls))
    names = set(own_fields(cls))
    lines = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        lines.setdefault(tok.start[0], []).append(tok)
    found = []
    for toks in lines.values():
        if len(toks) > 2 and toks[0].type == tokenize.INDENT:
            toks = toks[1:]
        if toks[0].type == tokenize.NAME and toks[0].string in names and toks[1].string == ":" \
                and any(t.type == tokenize.COMMENT for t in toks):
            found.append(toks[0].string)
    return found


def test_the_entry_parser():
    doc = """Summary.

    Attributes:
        voxel_rel: a fraction
            continued: not an entry
        voxel (float | None): metres
    Returns:
        other: not an attribute
    """
    assert attribute_entries(doc) == {"voxel_rel", "voxel"}
    # a section on the docstring's first line is no section to griffe (mkdocstrings) either
    assert attribute_entries("Attributes:\n            weights: a name\n") == set()
    assert attribute_entries("No section.") == set()


@pytest.mark.parametrize("cls", options_classes(), ids=lambda c: c.__qualname__)
def test_every_field_is_described_in_the_attributes_section(cls):
    missing = [name for name in own_fields(cls) if name not in attribute_entries(cls.__doc__)]
    assert missing == [], f"{cls.__module__}.{cls.__qualname__}: fields not in its Attributes section"


@pytest.mark.parametrize("cls", options_classes(), ids=lambda c: c.__qualname__)
def test_no_field_is_described_only_by_a_trailing_comment(cls):
    assert commented_fields(cls) == [], f"{cls.__module__}.{cls.__qualname__}"
