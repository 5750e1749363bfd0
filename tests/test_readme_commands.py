"""Every command a page of the documentation shows is real. The pages: README.md, every page
under docs/ (found when the test runs) and the model card. In their fenced code blocks, the
``regtool`` subcommands and their flags exist in the CLI's parser, the example scripts exist (or the
block writes them) and take the flags given, the ``pip install`` extras are declared in setup.cfg,
the Python snippets compile and name importable regtool objects, and the keyword options of a
``register`` call with a named method are that method's. In the prose, every ``examples/`` script
a code span names exists, a span that is a command is checked as a block line is, a ``--flag``
span exists in the command its paragraph speaks of (or, when it names none, in some command), and
a ``name=value`` span or a table row's option spans are options of the method named beside them.
Each page is parsed as it stands when the test runs."""
import argparse
import ast
import configparser
import dataclasses
import functools
import importlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from regtool.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)
SPAN = re.compile(r"(?<!`)`([^`]+)`(?!`)")   # a code span, which may wrap onto the next line
SCRIPT = re.compile(r"(?<![\w./-])(?:\./)?(examples/[\w./-]+\.(?:py|sh))\b")
FLAG = re.compile(r"^--[a-zA-Z][\w-]*")
OPTION = re.compile(r"^([a-z_][a-z0-9_]*)=(?!=)")
IDENT = re.compile(r"^[a-z][a-z0-9]*(?:_[a-z0-9]+)+$")   # option-like: snake_case with an underscore
SHELL, PYTHON = {"", "bash", "sh", "shell", "console"}, {"python", "py"}
COMMAND_STARTS = ("regtool ", "python -m regtool", "python3 -m regtool", "python examples/", "python3 examples/",
                  "examples/", "./examples/", "torchrun ", "pip install")
_MISSING = object()


def pages():
    """(name, path) of every page the test reads: README, docs/**/*.md, the model card."""
    found = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "regtool" / "weights" / "MODEL_CARD.md"]
    return [(str(path.relative_to(ROOT)), path) for path in found]


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _options(parser):
    return {s for action in parser._actions for s in action.option_strings}


def _extras():
    (cfg := configparser.ConfigParser()).read(ROOT / "setup.cfg")
    return set(cfg["options.extras_require"]) if cfg.has_section("options.extras_require") else set()


@functools.lru_cache(maxsize=None)
def script_flags(script: str) -> frozenset | None:
    """The ``--flags`` an example script's argparse parser declares (the string literals given to
    ``add_argument``), or None when that cannot be read from its source (a shell script, or
    none declared in the file)."""
    path = ROOT / script.removeprefix("./")
    if path.suffix != ".py" or not path.is_file():
        return None
    flags = {arg.value for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument"
             for arg in node.args if isinstance(arg, ast.Constant) and str(arg.value).startswith("--")}
    return frozenset(flags | {"--help"}) if flags else None


@functools.lru_cache(maxsize=None)
def method_options(method: str) -> frozenset | None:
    """The option names ``register(..., method=method, **options)`` takes: the backend's Options
    fields and register's verification options; None for a name that is not a method."""
    import regtool
    from regtool.api import VERIFICATION_OPTIONS
    from regtool.backends.registry import get_backend_class

    if method not in regtool.methods():
        return None
    return frozenset({f.name for f in dataclasses.fields(get_backend_class(method).Options)} | set(VERIFICATION_OPTIONS))


@functools.lru_cache(maxsize=None)
def known_names(with_methods: bool = True) -> frozenset:
    """The options of register: its own parameters, the fields of PreprocessOptions and
    RefineOptions and (with_methods) every method's options."""
    import inspect

    import regtool
    from regtool.preprocess import PreprocessOptions
    from regtool.refine import RefineOptions

    names = set(inspect.signature(regtool.register).parameters)
    for method in regtool.methods() if with_methods else ():
        names |= method_options(method)
    for cls in (PreprocessOptions, RefineOptions):
        names |= {f.name for f in dataclasses.fields(cls)}
    return frozenset(names)


@functools.lru_cache(maxsize=None)
def public_parameters() -> frozenset:
    """The parameter and field names of regtool's public names (Observation's fields, the
    parameters of its methods and of every public function) and of the training configs."""
    import inspect

    import regtool
    from regtool.train import config

    names = set()
    objects = [getattr(regtool, n) for n in dir(regtool) if not n.startswith("_")]
    objects += [getattr(o, n) for o in list(objects) if inspect.isclass(o) for n in vars(o) if not n.startswith("_")]
    objects += [o for o in vars(config).values() if dataclasses.is_dataclass(o)]
    for obj in objects:
        obj = getattr(obj, "__func__", obj)
        if dataclasses.is_dataclass(obj):
            names |= {f.name for f in dataclasses.fields(obj)}
        if callable(obj):
            try:
                names |= set(inspect.signature(obj).parameters)
            except (TypeError, ValueError):
                pass
    return frozenset(names)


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


def _check_options_json(text, where):
    """--options '{"method": {"option": value}}': each method's options are its own."""
    try:
        given = json.loads(text)
    except json.JSONDecodeError:
        return []   # a placeholder such as JSON
    problems = []
    for method, opts in (given.items() if isinstance(given, dict) else []):
        known = method_options(method)
        if known is None:
            problems.append(f"{where}: --options names {method!r}, which is not a method")
        elif isinstance(opts, dict):
            problems += [f"{where}: method {method} has no option {k!r}" for k in opts if k not in known]
    return problems


def _check_regtool(args, parser, where):
    """args: what follows ``regtool`` on the line."""
    sub = next((a for a in args if not a.startswith("-")), None)
    if sub is None:
        return [f"{where}: regtool has no option {a}" for a in args if a not in _options(parser)]
    if sub not in _subparsers(parser):
        return [f"{where}: regtool has no subcommand {sub!r}"]
    known = _options(_subparsers(parser)[sub])
    rest = args[args.index(sub) + 1:]
    flags = [a.split("=")[0] for a in rest if a.startswith("--") and a != "--"]
    problems = [f"{where}: regtool {sub} has no option {f}" for f in flags if f not in known]
    for flag, value in zip(rest, rest[1:]):
        if flag == "--options":
            problems += _check_options_json(value, where)
    return problems


def _check_shell_line(line, parser, where, written=()):
    """written: files an earlier line of the same block wrote (``> name``), which may run."""
    problems = []
    for head, *rest in _commands(line):
        if head in ("python", "python3") and rest[:2] == ["-m", "regtool"]:
            problems += _check_regtool(rest[2:], parser, where)
        elif head == "torchrun" and "regtool" in rest and rest[rest.index("regtool") - 1] == "-m":
            problems += _check_regtool(rest[rest.index("regtool") + 1:], parser, where)
        elif head == "regtool":
            problems += _check_regtool(rest, parser, where)
        else:
            is_python = head in ("python", "python3") and rest[:1] != ["-m"] and rest
            script, args = (rest[0], rest[1:]) if is_python else (head, rest)
            if script.startswith(("examples/", "./examples/")) or script.endswith(".py"):
                if script in written:
                    pass
                elif not (ROOT / script).is_file():
                    problems.append(f"{where}: no file {script}")
                elif (flags := script_flags(script)) is not None:
                    problems += [f"{where}: {script} has no option {a.split('=')[0]}" for a in args
                                 if FLAG.match(a) and a.split("=")[0] not in flags]
        if "install" in rest and "pip" in [head, *rest[:rest.index("install")]]:
            for extras in re.findall(r"\[([^\]]*)\]", " ".join(rest[rest.index("install") + 1:])):
                problems += [f"{where}: setup.cfg declares no extra {e.strip()!r}"
                             for e in extras.split(",") if e.strip() not in _extras()]
    return problems


def _written(line):
    """Files a shell line writes with ``>``."""
    try:
        tokens = list(shlex.shlex(line, posix=True, punctuation_chars=True))
    except ValueError:
        return set()
    return {b for a, b in zip(tokens, tokens[1:]) if a == ">"}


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


def _check_register_calls(tree, where, prose=False):
    """register / register_many calls with a literal method name: their keyword options are the
    method's (register's own parameters apart)."""
    import inspect

    import regtool

    own = set(inspect.signature(regtool.register).parameters) - {"options"}
    problems = []
    for node in ast.walk(tree):
        name = getattr(node, "func", None)
        name = getattr(name, "attr", getattr(name, "id", None))
        if not isinstance(node, ast.Call) or name not in ("register", "register_many"):
            continue
        keywords = {k.arg: k.value for k in node.keywords if k.arg}
        method = keywords.get("method", ast.Constant("cvsi"))
        if not (isinstance(method, ast.Constant) and isinstance(method.value, str)):
            continue
        known = method_options(method.value)
        if known is None and (prose or "register_backend" in ast.unparse(tree)):
            continue   # a method of the page's own (an example backend)
        if known is None:
            problems.append(f"{where}: register names method {method.value!r}, which is not a method")
            continue
        problems += [f"{where}: method {method.value} has no option {k!r}" for k in keywords
                     if k not in own and k not in known]
    return problems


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
    problems = [f"{where}: {name} does not resolve" for name in dict.fromkeys(names) if not _resolves(name)]
    return problems + _check_register_calls(tree, where)


def _command_of_span(span):
    """The command a code span names: ("regtool", SUB), ("script", PATH) or None."""
    words = span.replace("python -m regtool", "regtool").replace("python3 -m regtool", "regtool").split()
    if len(words) >= 2 and words[0] == "regtool" and not words[1].startswith("-"):
        return ("regtool", words[1])
    scripts = SCRIPT.findall(span)
    return ("script", scripts[0]) if scripts else None


def _flag_exists(flag, commands, parser):
    """Whether one of ``commands`` (("regtool", SUB) or ("script", PATH)) takes ``flag``; with
    none named, whether some regtool subcommand or example script does."""
    if not commands:
        every = set().union(*(_options(p) for p in _subparsers(parser).values()))
        scripts = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "examples").glob("*.py"))]
        return flag in every or any(flag in (script_flags(s) or ()) for s in scripts)
    for kind, name in commands:
        if kind == "regtool" and (name not in _subparsers(parser) or flag in _options(_subparsers(parser)[name])):
            return True
        if kind == "script" and (ROOT / name).is_file() and flag in (script_flags(name) or {flag}):
            return True
    return False


def _check_table_row(row, where):
    """A table row whose first cell names methods: its option spans are options of each method's
    own Options (register's options of every method are not one method's)."""
    from regtool.api import VERIFICATION_OPTIONS

    cells = row.strip().strip("|").split("|")
    methods = [m for m in SPAN.findall(cells[0]) if method_options(m) is not None]
    problems = []
    for span in (sp for cell in cells for sp in SPAN.findall(cell)):
        match = OPTION.match(span)
        name = match.group(1) if match else span if IDENT.match(span) and span in known_names() else None
        if name is None or method_options(name) is not None:
            continue
        problems += [f"{where}: method {m} has no option {name!r}" for m in methods
                     if name not in method_options(m) - set(VERIFICATION_OPTIONS)]
    return problems


def _check_prose(text, parser, where):
    """The code spans of one paragraph of prose (no fenced blocks): its scripts and command spans,
    then its ``--flag`` spans against the commands it names and its ``name=value`` spans against
    the methods it names (any command or method when it names none)."""
    import regtool

    spans = [" ".join(span.split()) for span in SPAN.findall(text)]
    problems, commands, methods = [], [], []
    for span in spans:
        if not span.startswith(COMMAND_STARTS) or (span.startswith(("examples/", "./examples/")) and " " not in span):
            problems += [f"{where}: no file {s}" for s in SCRIPT.findall(span) if not (ROOT / s).is_file()]
        else:
            try:
                problems += _check_shell_line(span, parser, where)
            except ValueError as exc:
                problems.append(f"{where}: {exc}: {span}")
        if (command := _command_of_span(span)) is not None:
            commands.append(command)
        methods += [span] if method_options(span) is not None else []
        methods += [m for m in re.findall(r"""method=["'](\w+)["']""", span) if method_options(m) is not None]
        if span.startswith(("register(", "regtool.register(")):
            try:
                problems += _check_register_calls(ast.parse(span.removeprefix("regtool.")), where, prose=True)
            except SyntaxError:
                pass
    every_method = set().union(*(method_options(m) for m in regtool.methods()))
    for span in spans:
        flag = FLAG.match(span)
        if flag and not _flag_exists(flag.group(0), commands, parser):
            named = ", ".join(name for _, name in commands) or "any command"
            problems.append(f"{where}: {flag.group(0)} is no option of {named}")
        option = OPTION.match(span)
        if option is None:
            continue
        name = option.group(1)
        if methods and name in every_method - known_names(with_methods=False) \
                and not any(name in method_options(m) for m in methods):
            problems.append(f"{where}: {name!r} is no option of {', '.join(dict.fromkeys(methods))}")
        elif methods and name not in known_names() | public_parameters():
            problems.append(f"{where}: {name!r} is no option of {', '.join(dict.fromkeys(methods))}, "
                            "nor of register or a public regtool name")
    return problems


def page_problems(text, parser, name="README.md"):
    problems = []
    prose = text
    for match in FENCE.finditer(text):
        label, body = match.group(1).lower(), match.group(2)
        first = text.count("\n", 0, match.start()) + 2
        if label in PYTHON:
            problems += _check_python(body, f"{name}:{first}")
        elif label in SHELL:
            written = set()
            for n, line in enumerate(re.sub(r"\\\n", " ", body).splitlines()):
                try:
                    problems += _check_shell_line(line, parser, f"{name}:{first + n}", written)
                except ValueError as exc:   # unbalanced quotes: prose in an unlabeled block is fine
                    problems += [f"{name}:{first + n}: {exc}"] if label else []
                written |= _written(line)
        prose = prose.replace(match.group(0), "\n" * match.group(0).count("\n"))
    line_no = 1
    for paragraph in re.split(r"(\n\s*\n)", prose):
        where = f"{name}:{line_no}"
        rows = [r for r in paragraph.splitlines() if r.lstrip().startswith("|")]
        for row in rows:
            problems += _check_table_row(row, where)
        problems += _check_prose("\n".join(r for r in paragraph.splitlines() if r not in rows), parser, where)
        line_no += paragraph.count("\n")
    return problems


readme_problems = page_problems


@pytest.fixture(scope="module")
def parser():
    return build_parser()   # every subcommand's arguments


@pytest.mark.parametrize("name,path", pages(), ids=[name for name, _ in pages()])
def test_the_commands_scripts_flags_and_options_a_page_names_are_real(parser, name, path):
    assert page_problems(path.read_text(), parser, name) == []


def test_every_docs_page_and_the_model_card_are_read():
    names = {name for name, _ in pages()}
    assert {"README.md", "regtool/weights/MODEL_CARD.md", "docs/methods.md"} <= names
    assert all(f"docs/{p.relative_to(ROOT / 'docs')}" in names for p in (ROOT / "docs").rglob("*.md"))


def test_the_checker_catches_made_up_commands(parser):
    text = ("```bash\nregtool frobnicate --x 1\nregtool bench --no-such-flag  # a comment\n"
            "regtool bench --data challenging --pairs 4 && python examples/no_such_script.py\n"
            "pip install -e \".[test,no_such_extra]\"\n"
            "python examples/results_table.py --no-such-script-flag 1\n"
            "regtool bench --data x --options '{\"ppf\": {\"no_such_option\": 1}}' --out r\n```\n\n"
            "```python\nimport regtool\nfrom regtool.api import no_such_name\nregtool.not_here()\n"
            "regtool.register(q, r, method=\"fpfh_ransac\", pool=None)\n```\n\n"
            "Prose: `examples/not_a_script.py` and `regtool bench --made-up`; `regtool bench` takes\n"
            "`--data` and `--invented-flag`.\n\n`ppf` takes `voxel_rel=0.05`, not `made_up_option=3` nor `pool=None`.\n\n"
            "| method | option |\n|---|---|\n| `ppf` | `voxel_rel`, `refine_top` |\n| `cvsi` | `score_rel` |\n")
    found = "\n".join(page_problems(text, parser))
    for expected in ("no subcommand 'frobnicate'", "regtool bench has no option --no-such-flag",
                     "no file examples/no_such_script.py", "no extra 'no_such_extra'",
                     "examples/results_table.py has no option --no-such-script-flag",
                     "method ppf has no option 'no_such_option'",
                     "regtool.api.no_such_name does not resolve", "regtool.not_here does not resolve",
                     "method fpfh_ransac has no option 'pool'", "no file examples/not_a_script.py",
                     "regtool bench has no option --made-up", "--invented-flag is no option of",
                     "'made_up_option' is no option of ppf", "'pool' is no option of ppf", "method ppf has no option 'refine_top'",
                     "method cvsi has no option 'score_rel'"):
        assert expected in found, found
    for fine in ("--data", "--pairs", "'test'", "voxel_rel"):
        assert fine not in found, found


def test_a_script_the_block_writes_may_run(parser):
    text = "```bash\ngit show HEAD:examples/x.py > x_old.py\npython x_old.py --any\n```\n"
    assert page_problems(text, parser) == []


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
