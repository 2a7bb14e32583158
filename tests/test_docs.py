"""The repository stands alone: every document a file refers to (``*.md``) exists in the repository,
and nothing points at design notes outside it."""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from pathlib import Path

from conftest import ROOT

#: a path-like token ending in .md (a URL's is skipped: it names no file of the repository)
DOC_REF = re.compile(r"(?<![\w./:-])((?:\.{1,2}/|[\w-]+/)*[\w.-]+\.md)\b")
OUTSIDE = re.compile(r"\.\./shared|/work/shared|shared/design|shared/paper|/work/main")


def repository_files() -> list[Path]:
    """Tracked and new (not ignored) files, without links and binaries."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split("\n")
    files = []
    for name in filter(None, out):
        p = ROOT / name
        if p.is_symlink() or not p.is_file():
            continue
        try:
            p.read_text()
        except UnicodeDecodeError:
            continue
        files.append(p)
    return files


def doc_references(path: Path) -> list[tuple[int, str]]:
    refs = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        for m in DOC_REF.finditer(line):
            if "://" not in line[max(0, m.start() - 8):m.start()]:
                refs.append((n, m.group(1)))
    return refs


def test_every_referenced_document_exists_in_the_repository():
    missing = []
    for f in repository_files():
        if f.name == "test_docs.py":          # its own examples of references
            continue
        for n, ref in doc_references(f):
            if not ((ROOT / ref).is_file() or (f.parent / ref).is_file()):
                missing.append(f"{f.relative_to(ROOT)}:{n}: {ref}")
    assert not missing, "references to documents that are not in the repository:\n" + "\n".join(missing)


def test_nothing_points_outside_the_repository():
    found = [f"{f.relative_to(ROOT)}:{n}: {line.strip()}"
             for f in repository_files() if f.name != "test_docs.py"
             for n, line in enumerate(f.read_text().splitlines(), start=1) if OUTSIDE.search(line)]
    assert not found, "\n".join(found)


def test_the_design_documents_are_in_docs():
    names = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert {"ARCHITECTURE.md", "CANOPEN.md", "GEOMETRY.md", "PAPER.md", "CONVENTIONS.md"} <= names


#: one page per task a user has (the README's table of contents points at each)
USER_PAGES = ("install.md", "real-cell.md", "trajectories.md", "json-rpc.md", "configuration.md",
              "daemon.md", "faults.md", "controllers.md", "testing.md", "performance.md")


def test_the_readme_is_a_front_page_with_every_page_in_its_contents():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    assert "make demo" in readme and "make test" in readme
    pages = sorted(p.name for p in (ROOT / "docs").glob("*.md"))
    assert set(USER_PAGES) <= set(pages)
    missing = [p for p in pages if f"](docs/{p})" not in readme]
    assert not missing, f"pages the README's contents do not list: {missing}"


def test_the_checker_sees_a_dangling_reference(tmp_path):
    f = tmp_path / "x.py"
    f.write_text('"""See STYLE.md and docs/PAPER.md; https://example.org/a.md is a URL."""\n')
    assert doc_references(f) == [(1, "STYLE.md"), (1, "docs/PAPER.md")]


#: the commands the package installs (pyproject.toml's [project.scripts])
SCRIPTS = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


def test_past_figures_are_dated_json_of_benchmarks_that_exist():
    results = sorted((ROOT / "bench" / "results").glob("*.json"))
    assert results
    for f in results:
        data = json.loads(f.read_text())
        assert f.name.startswith(data["date"] + "-"), f.name
        command = data["bench"].split()[0]       # a script of bench/, or a command arrowd installs
        assert (ROOT / command).is_file() or command in SCRIPTS, data["bench"]
    page = (ROOT / "docs" / "performance.md").read_text()
    scripts = set(re.findall(r"`(bench/\w+\.py)", page))
    assert scripts and all((ROOT / s).is_file() for s in scripts), scripts
