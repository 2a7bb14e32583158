"""docs/json-rpc.md describes every method the daemon registers, with exactly its parameters, every
error code and every notification topic, and nothing else."""

from __future__ import annotations

import ast
import enum
import re

from arrowd.server import DEFAULT_TOPICS, errors

from conftest import ROOT

PAGE = ROOT / "docs/json-rpc.md"


def registered_methods() -> dict[str, set[str]]:
    """Every ``X.register("name", handler, params=(...))`` in arrowd/: method -> its parameters.
    Read from the source, so it holds wherever the registrations live."""
    found: dict[str, set[str]] = {}
    for path in (ROOT / "arrowd").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "register" and node.args
                    and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
                continue
            params = next((kw.value for kw in node.keywords if kw.arg == "params"), None)
            if params is None:
                continue
            names = ast.literal_eval(params)
            found[node.args[0].value] = set(names)
    return found


def page_sections() -> dict[str, str]:
    """'## Title' -> its text."""
    parts = re.split(r"^## (.+)$", PAGE.read_text(), flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts), 2)}


def entries(text: str) -> dict[str, str]:
    """'### `name`' -> its text."""
    parts = re.split(r"^### `([\w.]+)`$", text, flags=re.M)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts), 2)}


def documented_params(text: str) -> set[str]:
    """The backticked names of the 'Parameters:' paragraph outside parentheses (which describe them)."""
    m = re.search(r"^Parameters: (.*?)(?:\n\n|\Z)", text, flags=re.M | re.S)
    assert m, "no 'Parameters:' paragraph"
    if m.group(1).startswith("none"):
        return set()
    line, previous = m.group(1), None
    while line != previous:
        previous, line = line, re.sub(r"\([^()]*\)", "", line)
    return set(re.findall(r"`(\w+)`", line))


def test_every_registered_method_is_documented_with_its_parameters():
    methods = registered_methods()
    assert {"status", "run", "move_to", "subscribe", "server_info"} <= set(methods)
    documented = entries(page_sections()["Methods"])
    assert set(documented) == set(methods), (
        f"registered, not documented: {sorted(set(methods) - set(documented))}; "
        f"documented, not registered: {sorted(set(documented) - set(methods))}")
    wrong = {name: (sorted(documented_params(text)), sorted(methods[name]))
             for name, text in documented.items() if documented_params(text) != methods[name]}
    assert not wrong, f"method: (documented, registered) parameters: {wrong}"


def test_every_error_code_is_documented():
    values = list(vars(errors).values())
    values += [m for v in values if isinstance(v, type) and issubclass(v, enum.IntEnum) for m in v]
    codes = {int(v) for v in values if isinstance(v, int) and not isinstance(v, bool) and -32768 <= v <= -32000}
    assert len(codes) >= 12
    table = set(int(c) for c in re.findall(r"^\| (-32\d{3}) \|", page_sections()["Errors"], flags=re.M))
    assert table == codes, f"undocumented: {sorted(codes - table)}; not codes: {sorted(table - codes)}"


def test_every_notification_topic_is_documented():
    assert set(entries(page_sections()["Notifications"])) == set(DEFAULT_TOPICS)


def test_the_page_parser_sees_parameters():
    assert documented_params("Parameters: none. Powers.") == set()
    assert documented_params("Parameters: `pose` (`[x, y]`, required), `wait` (bool), `record` (a path).\n\n"
                             ) == {"pose", "wait", "record"}
    assert documented_params("Parameters: exactly one of `samples`, `moves` and `upload`; `record` (a\n"
                             "path), `approach` (bool).") == {"samples", "moves", "upload", "record", "approach"}
