"""Every command README.md shows in a fenced code block is real: its ``regtool`` subcommands and
their flags exist in the CLI's parser, the example scripts exist, the ``pip install`` extras are
declared in setup.cfg, and its Python snippets compile and name importable regtool objects.
The README is parsed as it stands when the test runs."""
import argparse
import ast
import configparser
import importlib
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from regtool.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)
SHELL, PYTHON = {"", "bash", "sh", "shell", "console"}, {"python", "py"}
_MISSING = object()


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _options(parser):
    return {s for action in parser._actions for s in action.option_strings}


def _extras():
    (cfg := configparser.ConfigParser()).read(ROOT / "setup.cfg")
    return set(cfg["options.extras_require"]) if cfg.has_section("options.extras_require") else set()


def _commands(line):
    """The simple commands of one shell line, each a token list, with comments and VAR=value
    prefixes dropped. Raises ValueError on unbalanced quotes."""
    lexer = shlex.shlex(line.removeprefix("$ "), posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    command = []
    for token in [*lexer, ";"]:
        if token in ("&&", "||", ";", "|", "&"):
            while command and re.fullmatch(r"\w+=.*", command[0]):
                command.pop(0)
            if command:
                yield command
            command = []
        else:
            command.append(token)


def _check_regtool(args, parser, where):
    """args: what follows ``regtool`` on the line."""
    sub = next((a for a in args if not a.startswith("-")), None)
    if sub is None:
        return [f"{where}: regtool has no option {a}" for a in args if a not in _options(parser)]
    if sub not in _subparsers(parser):
        return [f"{where}: regtool has no subcommand {sub!r}"]
    known = _options(_subparsers(parser)[sub])
    flags = [a.split("=")[0] for a in args[args.index(sub) + 1:] if a.startswith("--") and a != "--"]
    return [f"{where}: regtool {sub} has no option {f}" for f in flags if f not in known]


def _check_shell_line(line, parser, where):
    problems = []
    for head, *rest in _commands(line):
        if head in ("python", "python3") and rest[:2] == ["-m", "regtool"]:
            problems += _check_regtool(rest[2:], parser, where)
        elif head == "torchrun" and "regtool" in rest and rest[rest.index("regtool") - 1] == "-m":
            problems += _check_regtool(rest[rest.index("regtool") + 1:], parser, where)
        elif head == "regtool":
            problems += _check_regtool(rest, parser, where)
        else:
            script = rest[0] if head in ("python", "python3") and rest[:1] != ["-m"] and rest else head
            if script.startswith(("examples/", "./examples/")) or script.endswith(".py"):
                problems += [] if (ROOT / script).is_file() else [f"{where}: no file {script}"]
        if "install" in rest and "pip" in [head, *rest[:rest.index("install")]]:
            for extras in re.findall(r"\[([^\]]*)\]", " ".join(rest[rest.index("install") + 1:])):
                problems += [f"{where}: setup.cfg declares no extra {e.strip()!r}"
                             for e in extras.split(",") if e.strip() not in _extras()]
    return problems


def _resolves(dotted):
    """Whether a dotted path names an object, importing the longest module prefix it needs."""
    parts = dotted.split(".")
    for n in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:n]))
        except ImportError:
            continue
        return all((obj := getattr(obj, name, _MISSING)) is not _MISSING for name in parts[n:])
    return False


def _dotted(node):
    names = []
    while isinstance(node, ast.Attribute):
        node, names = node.value, [node.attr] + names
    return ".".join([node.id] + names) if isinstance(node, ast.Name) else None


def _check_python(source, where):
    try:
        tree = compile(source, where, "exec", ast.PyCF_ONLY_AST)
    except SyntaxError as exc:
        return [f"{where}: does not compile: {exc}"]
    bound, names = {"regtool": "regtool"}, []   # local name -> the regtool path it stands for
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "regtool":
                    names.append(alias.name)
                    bound[alias.asname or "regtool"] = alias.name if alias.asname else "regtool"
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "regtool":
            for alias in node.names:
                bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
                names.append(bound[alias.asname or alias.name])
    for node in ast.walk(tree):
        path = _dotted(node) if isinstance(node, ast.Attribute) else None
        if path and isinstance(node.ctx, ast.Load) and path.split(".")[0] in bound:
            head, _, tail = path.partition(".")
            names.append(f"{bound[head]}.{tail}")
    return [f"{where}: {name} does not resolve" for name in dict.fromkeys(names) if not _resolves(name)]


def readme_problems(text, parser):
    problems = []
    for match in FENCE.finditer(text):
        label, body = match.group(1).lower(), match.group(2)
        first = text.count("\n", 0, match.start()) + 2
        if label in PYTHON:
            problems += _check_python(body, f"README.md:{first}")
        elif label in SHELL:
            for n, line in enumerate(re.sub(r"\\\n", " ", body).splitlines()):
                try:
                    problems += _check_shell_line(line, parser, f"README.md:{first + n}")
                except ValueError as exc:   # unbalanced quotes: prose in an unlabeled block is fine
                    problems += [f"README.md:{first + n}: {exc}"] if label else []
    return problems


@pytest.fixture(scope="module")
def parser():
    return build_parser()   # every subcommand's arguments


def test_readme_commands_are_real(parser):
    assert readme_problems((ROOT / "README.md").read_text(), parser) == []


def test_the_checker_catches_made_up_commands(parser):
    text = ("```bash\nregtool frobnicate --x 1\nregtool bench --no-such-flag  # a comment\n"
            "regtool bench --data challenging --pairs 4 && python examples/no_such_script.py\n"
            "pip install -e \".[test,no_such_extra]\"\n```\n\n"
            "```python\nimport regtool\nfrom regtool.api import no_such_name\nregtool.not_here()\n```\n")
    found = "\n".join(readme_problems(text, parser))
    for expected in ("no subcommand 'frobnicate'", "regtool bench has no option --no-such-flag",
                     "no file examples/no_such_script.py", "no extra 'no_such_extra'",
                     "regtool.api.no_such_name does not resolve", "regtool.not_here does not resolve"):
        assert expected in found, found
    assert "--data" not in found and "--pairs" not in found and "'test'" not in found, found


def test_the_cheap_commands_run(parser):
    script = Path(sys.executable).with_name("regtool")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "regtool"]
    out = subprocess.run(command + ["--version"], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.startswith("regtool ")
    if "methods" in _subparsers(parser):
        # a fresh interpreter's list: tests register extra backends in this one
        expected = subprocess.run([sys.executable, "-c", "import regtool; print(*regtool.methods())"],
                                  capture_output=True, text=True, timeout=60, check=True, cwd=ROOT)
        out = subprocess.run([sys.executable, "-m", "regtool", "methods"], capture_output=True,
                             text=True, timeout=60, check=True, cwd=ROOT)
        assert out.stdout.split() == expected.stdout.split() and "cvsi" in out.stdout.split()
