"""The docs name only what exists: every module path (``arrowd.x.y``, ``drivers.x``,
``sim_plant.x``, ``oracles.x``) and every repository path (``bench/x.py``, ``tests/test_*.py``,
``config/x.yaml``) that ``README.md`` or a page of ``docs/`` names in backticks (inline or in a
fenced block) is a module, a name defined in one, or a file of the repository, so a page cannot
keep naming a module that was moved or removed.

A dotted name resolves when its longest prefix that is a module (a ``.py`` file or a package) is
followed by nothing, by a submodule, or by a name that module defines or imports at its top level
(``arrowd.loop.cycle.Cycle.step``: ``Cycle`` must be defined in ``arrowd/loop/cycle.py``; what
follows a class is not checked).  Entry-point groups (``arrowd.soft_plant``, from
``pyproject.toml``) and file names (``arrowd.service``) are names too, not modules.

Run as a script (``python tests/test_docs_paths.py``) it prints every stale name with its page and
line.
"""

from __future__ import annotations

import ast
import functools
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: where a dotted module name's files are: the packages, and the tests' oracles (``tests/`` is on
#: the tests' path, so they are imported as ``oracles.*``)
PACKAGE_DIRS = {"arrowd": ROOT / "arrowd", "drivers": ROOT / "drivers",
                "sim_plant": ROOT / "sim_plant", "oracles": ROOT / "tests" / "oracles"}
#: the repository's top-level directories whose paths a page may name
TREE_DIRS = ("arrowd", "drivers", "sim_plant", "tests", "bench", "tools", "config", "examples",
             "docs", "systemd")

#: a backtick span (inline code) or a fenced block
INLINE = re.compile(r"`([^`\n]+)`")
FENCE = re.compile(r"^```")
#: a dotted name under one of the packages: arrowd.loop.cycle, drivers.Master, oracles.joint
DOTTED = re.compile(r"(?<![\w./-])((?:" + "|".join(PACKAGE_DIRS) + r")(?:\.\w+)+)")
#: a path under one of the top-level directories, with or without a file at its end
PATH = re.compile(r"(?<![\w./-])((?:" + "|".join(TREE_DIRS) + r")/[\w.*@/-]*)")
#: a dotted token that names a file rather than a module (``arrowd.service``, ``cell.yaml``)
FILE_SUFFIX = re.compile(r"\.(py|md|yaml|yml|json|csv|txt|npz|mat|eds|dcf|toml|service|sock|log|"
                         r"netdev|network|nbi|nbc|lock)$")


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def code_spans(text: str) -> list[tuple[int, str]]:
    """(line number, text) of every inline code span and every line of a fenced block."""
    spans, fenced = [], False
    for n, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if fenced:
            spans.append((n, line))
        else:
            spans.extend((n, m.group(1)) for m in INLINE.finditer(line))
    return spans


@functools.cache
def entry_point_groups() -> frozenset[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return frozenset(project.get("entry-points", {}))


def module_file(parts: tuple[str, ...]) -> Path | None:
    """The file of module ``parts`` (a package's ``__init__.py``; a namespace package's directory),
    or None."""
    base = PACKAGE_DIRS[parts[0]].joinpath(*parts[1:])
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return base if base.is_dir() else None


@functools.cache
def top_level_names(path: Path) -> frozenset[str]:
    """What a module defines or imports at its top level (and in its top-level ``if``/``try``),
    with what a ``*`` import of another module of the tree brings in; nothing for a namespace
    package's directory (its submodules are files)."""
    names: set[str] = set()
    if path.is_dir():
        return frozenset()

    def visit(body):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for t in targets:
                    names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
            elif isinstance(node, ast.ImportFrom) and node.names[0].name == "*":
                parts = tuple((node.module or "").split("."))
                source = module_file(parts) if parts[0] in PACKAGE_DIRS else None
                if source is not None:
                    names.update(n for n in top_level_names(source) if not n.startswith("_"))
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                names.update((a.asname or a.name).split(".")[0] for a in node.names)
            elif isinstance(node, (ast.If, ast.Try, ast.With)):
                visit(node.body)
                for h in getattr(node, "handlers", []):
                    visit(h.body)
                visit(getattr(node, "orelse", []))
                visit(getattr(node, "finalbody", []))

    visit(ast.parse(path.read_text()).body)
    return frozenset(names)


def dotted_resolves(name: str) -> bool:
    if name in entry_point_groups() or FILE_SUFFIX.search(name):
        return True
    parts = tuple(name.split("."))
    for k in range(len(parts), 0, -1):
        path = module_file(parts[:k])
        if path is not None:
            return k == len(parts) or parts[k] in top_level_names(path)
    return False


def path_resolves(token: str) -> bool:
    token = token.rstrip(".,;:)")
    if any(c in token for c in "*?["):
        return any(ROOT.glob(token))
    return (ROOT / token).exists() or (ROOT / token).is_symlink()


def stale_names(text: str) -> list[tuple[int, str]]:
    """(line, name) of every name in ``text``'s code that is no module, name or file of the tree."""
    found = []
    for n, span in code_spans(text):
        found += [(n, m.group(1)) for m in DOTTED.finditer(span)
                  if not dotted_resolves(m.group(1).rstrip("."))]
        found += [(n, m.group(1)) for m in PATH.finditer(span) if not path_resolves(m.group(1))]
    return found


def stale_in_pages() -> list[str]:
    return [f"{p.relative_to(ROOT)}:{n}: {name}" for p in pages()
            for n, name in stale_names(p.read_text())]


def test_the_docs_name_only_modules_and_files_that_exist():
    stale = stale_in_pages()
    assert not stale, "names in the docs that are no module, name or file of the tree:\n" + \
        "\n".join(stale)


def test_the_check_sees_a_stale_module_a_stale_name_and_a_stale_file():
    text = ("`arrowd.loop.transfer` and `arrowd.loop.cycle.Cycle.step` and\n"
            "`arrowd.loop.cycle.NoSuchThing` in `bench/cycle_cost.py --cycles 9`\n"
            "```sh\n.venv/bin/python bench/no_such_bench.py tests/test_e2e_*.py\n```\n"
            "`arrowd.soft_plant` (a group) `arrowd.service` `oracles.joint` `drivers.Master`\n"
            "`tests/oracles/nothing.py`, `docs/` and `sim_plant.plant.SimPlant.add_fault`\n")
    assert stale_names(text) == [(1, "arrowd.loop.transfer"), (2, "arrowd.loop.cycle.NoSuchThing"),
                                 (4, "bench/no_such_bench.py"), (7, "tests/oracles/nothing.py")]


if __name__ == "__main__":
    stale = stale_in_pages()
    print("\n".join(stale) or "no stale names")
    sys.exit(1 if stale else 0)
