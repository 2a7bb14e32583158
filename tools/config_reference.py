"""The configuration reference, docs/configuration.md, generated from the parsers so that it cannot drift.

Every key a configuration file may hold is read by a getter of :class:`arrowd.config.reader.Section`
(``float``, ``int``, ``bool``, ``str``, ``array``/``vector``/``range``, ``section``, ``sections``,
``raw``). This tool records what those getters are asked for while the shipped configurations,
``examples/real-cell.yaml`` and a few probes (fragments reaching branches no shipped file takes) are
loaded: the key path, its type, its default, its bounds or choices. A key's description is the
``#:`` comment of the dataclass field its value is stored in (the field named on the source line of
the getter's call, else a field of the key's own name); its unit comes from the key's suffix.

No key is listed here by hand (the probes only reach branches): a key added, removed or moved to
another parser (another module, ``sim_plant`` included) changes the page the next time it is
generated. A probe that no longer loads is reported on stderr and skipped.

    python tools/config_reference.py            # rewrite docs/configuration.md
    python tools/config_reference.py --check    # exit 1 if the page is not what it would generate
"""

from __future__ import annotations

import argparse
import ast
import importlib
import re
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from arrowd.config import load_config, reader
from arrowd.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs/configuration.md"

#: the files loaded, in this order (sections appear in the order their first key is read)
SHIPPED = ("config/arrow.yaml", "config/sim.yaml", "config/sim-rt.yaml", "config/vcan.yaml",
           "config/cell-6bus-fd.yaml", "config/tune.yaml", "examples/real-cell.yaml")

#: fragments over config/sim.yaml that reach branches no shipped file takes (each loaded alone)
PROBES = (
    "plant: {faults: [{at: 1.0, drive: 3, kind: emcy, code: 0x2310}]}",
    "plant: {faults: [{at: 1.0, drive: 3, kind: tpdo_drop, count: 5}]}",
    "plant: {faults: [{at: 1.0, drive: 3, kind: tpdo_drop, rate: 0.1}]}",
    "plant: {faults: [{at: 1.0, drive: 3, kind: encoder_jump, metres: 0.005}]}",
    "plant: {faults: [{at: 1.0, drive: 3, kind: blocked, force_n: 1000.0}]}",
    "plant: {faults: [{at: 1.0, kind: payload, kg: 2.0}]}",
    "plant: {faults: [{at: 0, drive: 3, kind: powered_off, until_file: /run/power-q3}]}",
    "plant: {initial_pose: [0.0, 0.0, -0.3, 0.0], encoder: {offsets_m: [0, 0, 0, 0, 0, 0]}}",
    "control: {extended_l1_friction: {xi: [50, 100, 25, 60, 3000, 100]}}",
)

#: key suffix -> unit (longest first); whole keys in UNIT_KEYS
UNIT_SUFFIXES = (
    ("_n_s_per_m", "N s/m"), ("_n_per_m", "N/m"), ("_kg_m2", "kg m²"), ("_m_s2", "m/s²"),
    ("_m_s", "m/s"), ("_per_speed_s", "s"), ("_counts", "counts"), ("_cycles", "cycles"),
    ("_bytes", "bytes"), ("_deg", "deg"), ("_hz", "Hz"), ("_us", "µs"), ("_ms", "ms"),
    ("_mb", "MiB"), ("_kg", "kg"), ("_m", "m"), ("_n", "N"), ("_s", "s"),
)
UNIT_KEYS = {"at": "s", "metres": "m", "kg": "kg", "bitrate": "bit/s", "data_bitrate": "bit/s",
             "counts_per_m": "counts/m", "home_pose": "m, m, m, rad", "initial_pose": "m, m, m, rad",
             "lambda": "1/s", "a_m": "1/s", "filter_omega_n": "rad/s", "rt_window_s": "s"}

GETTERS = ("float", "int", "bool", "str", "array", "vector", "range", "section", "sections", "raw")


@dataclass
class Key:
    path: str
    kind: str = ""
    defaults: list = field(default_factory=list)
    bounds: dict = field(default_factory=dict)
    choices: tuple | None = None
    shape: tuple | None = None
    guarded: bool = False           #: read only when present (``has`` first): optional
    callers: list = field(default_factory=list)


class Recorder:
    """Wraps Section's getters; records each key's first-level call (not the getters it calls)."""

    def __init__(self) -> None:
        self.keys: dict[str, Key] = {}
        self._depth = 0
        self._probed: set = set()       #: (id(section data), key) seen by has()
        self._saved: dict[str, Any] = {}

    def __enter__(self) -> "Recorder":
        for name in GETTERS + ("has",):
            original = getattr(reader.Section, name)
            self._saved[name] = original
            setattr(reader.Section, name, self._wrap(name, original))
        return self

    def __exit__(self, *exc) -> None:
        for name, original in self._saved.items():
            setattr(reader.Section, name, original)

    def _wrap(self, name: str, original):
        rec = self

        def getter(sec, key, *args, **kwargs):
            if name == "has":
                rec._probed.add((id(sec._data), key))
                return original(sec, key, *args, **kwargs)
            if rec._depth == 0 and isinstance(key, str):
                rec._record(name, sec, key, args, kwargs)
            rec._depth += 1
            try:
                return original(sec, key, *args, **kwargs)
            finally:
                rec._depth -= 1

        return getter

    def _record(self, name: str, sec, key: str, args: tuple, kwargs: dict) -> None:
        path = re.sub(r"\[\d+\]", "[]", sec.key_path(key))
        k = self.keys.setdefault(path, Key(path))
        k.kind = k.kind or name
        if name in ("array", "vector"):
            shape = args[0] if args else kwargs.get("shape", kwargs.get("n"))
            k.shape = tuple(shape) if isinstance(shape, (tuple, list)) else (shape,)
            args = args[1:]
        default = args[0] if args else kwargs.get("default", reader._REQUIRED)
        if (id(sec._data), key) in self._probed and default is reader._REQUIRED:
            k.guarded = True
        if default is not reader._REQUIRED or not k.guarded:
            text = _default_text(default)
            if text not in k.defaults:
                k.defaults.append(text)
        for b in ("above", "below", "minval", "maxval"):
            if kwargs.get(b) is not None:
                k.bounds[b] = kwargs[b]
        if kwargs.get("choices") is not None:
            k.choices = tuple(kwargs["choices"])
        frame = sys._getframe(2)
        caller = (frame.f_code.co_filename, frame.f_lineno)
        if caller not in k.callers:
            k.callers.append(caller)


def _num(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if v.is_integer() and abs(v) < 1e7:
            return str(int(v))
        return f"{v:g}"
    return str(v)


def _default_text(default: Any) -> str:
    if default is reader._REQUIRED:
        return "required"
    if default is None:
        return "none"
    if isinstance(default, np.ndarray):
        default = default.tolist()
    if isinstance(default, (list, tuple)):
        return "[" + ", ".join(_num(v) for v in default) + "]"
    if isinstance(default, str):
        return f"`{default}`"
    return _num(default)


def _unit(key: str) -> str:
    if key in UNIT_KEYS:
        return UNIT_KEYS[key]
    for suffix, unit in UNIT_SUFFIXES:
        if ("_" + key).endswith(suffix):
            return unit
    return ""


# ------------------------------------------------------------------ descriptions from the dataclasses
@dataclass
class FieldDoc:
    comment: str
    default: str | None


def _field_docs(path: Path) -> dict[str, list[FieldDoc]]:
    """Field name -> its ``#:`` comment and literal default, for every dataclass of one source file.

    A field's comment is the ``#:`` text after it, continued by ``#:`` lines below it when the next
    field has a comment of its own, else the ``#:`` lines just above it."""
    text = path.read_text()
    lines = text.splitlines()
    out: dict[str, list[FieldDoc]] = {}

    def trailing(line: str) -> str:
        code = line.split("#:", 1)
        return code[1].strip() if len(code) == 2 and code[0].strip() else ""

    def comment_lines(i: int, step: int) -> tuple[list[str], int]:
        got = []
        while 0 <= i < len(lines) and lines[i].strip().startswith("#:"):
            got.append(lines[i].strip()[2:].strip())
            i += step
        return (got[::-1] if step < 0 else got), i

    for node in ast.walk(ast.parse(text)):
        if not isinstance(node, ast.ClassDef):
            continue
        if not any("dataclass" in ast.unparse(d) for d in node.decorator_list):
            continue
        for item in node.body:
            if not (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)):
                continue
            own = trailing(lines[item.lineno - 1])
            if own:
                below, nxt = comment_lines(item.lineno, +1)
                if below and nxt < len(lines) and trailing(lines[nxt]):
                    own = " ".join([own] + below)
                comment = own
            else:
                comment = " ".join(comment_lines(item.lineno - 2, -1)[0])
            default = None
            if item.value is not None:
                try:
                    default = _default_text(ast.literal_eval(item.value))
                except ValueError:
                    default = None
            out.setdefault(item.target.id, []).append(FieldDoc(comment, default))
    return out


class Descriptions:
    def __init__(self, files: list[Path]) -> None:
        self._files: dict[Path, dict[str, list[FieldDoc]]] = {}
        for f in files:
            self._load(f)

    def _load(self, path: Path) -> dict[str, list[FieldDoc]]:
        if path not in self._files:
            try:
                self._files[path] = _field_docs(path)
            except (OSError, SyntaxError):
                self._files[path] = {}
        return self._files[path]

    def find(self, key: Key) -> FieldDoc | None:
        """The field a key's value is stored in: the one its getter's source line assigns, looked up
        in the caller's module first (found there, even without a comment, it is the answer), then
        anywhere, where it must be unambiguous."""
        name = key.path.rsplit(".", 1)[-1]
        named: list[str] = []
        for filename, lineno in key.callers:
            try:
                line = Path(filename).read_text().splitlines()[lineno - 1]
            except (OSError, IndexError):
                continue
            q = re.escape(name)
            m = re.search(r'(\w+)\s*=\s*[\w.]+\(\s*["\']' + q + r'["\']', line) or \
                re.search(r'\[\s*["\'](\w+)["\']\s*\]\s*=\s*[\w.]+\(\s*["\']' + q + r'["\']', line)
            if m and m.group(1) not in named:
                named.append(m.group(1))
        files = [Path(f) for f, _ in key.callers]
        for cand in named + [name]:
            for f in files:
                docs = self._load(f).get(cand)
                if docs:
                    return _unique(docs) if cand in named or _unique(docs) else None
            found = [d for docs in self._files.values() for d in docs.get(cand, ())]
            doc = _unique(found)
            if doc is not None:
                return doc
        return None


def _unique(docs: list[FieldDoc]) -> FieldDoc | None:
    """The one description among fields of one name (None when they differ or say nothing)."""
    texts = {d.comment for d in docs if d.comment}
    if len(texts) != 1:
        return None
    return next(d for d in docs if d.comment)


def _doc_files() -> list[Path]:
    files = sorted((ROOT / "arrowd" / "config").glob("*.py")) + [ROOT / "drivers" / "settings.py"]
    files += sorted((ROOT / "sim_plant").glob("*config*.py"))
    return [f for f in files if f.is_file()]


# ------------------------------------------------------------------ collection and rendering
def collect() -> tuple[dict[str, Key], list[str]]:
    """Load every file and probe under the recorder: the keys, and a warning per probe that failed."""
    try:                                # the soft plant may register parsers of its own sections
        importlib.import_module("sim_plant")
    except ImportError:
        pass
    warnings = []
    with Recorder() as rec:
        for name in SHIPPED:
            path = ROOT / name
            if not path.is_file():
                warnings.append(f"{name}: not found")
                continue
            try:
                load_config(path)
            except ConfigError as exc:
                warnings.append(f"{name}: {exc}")
        base = ROOT / "config" / "sim.yaml"
        with tempfile.TemporaryDirectory() as tmp:
            texts = [f"include: {base}\n{probe}\n" for probe in PROBES] + _derived_probes(Path(tmp))
            for n, text in enumerate(texts):
                probe = text.splitlines()[-1]
                path = Path(tmp) / f"probe{n}.yaml"
                path.write_text(text)
                try:
                    load_config(path)
                except ConfigError as exc:
                    warnings.append(f"probe {probe!r}: {exc}")
    return rec.keys, warnings


def _derived_probes(tmp: Path) -> list[str]:
    """Probes made from the example cell: each axis given every key of ``drives.defaults`` (an axis
    takes any of them), so that the per-axis keys are on the page too."""
    example = ROOT / "examples" / "real-cell.yaml"
    try:
        data = yaml.safe_load(example.read_text())
        defaults = data["drives"].pop("defaults")
        data["drives"]["axes"] = [{**defaults, **axis} for axis in data["drives"]["axes"]]
        data["drives"]["eds"] = str(ROOT / "config" / "arrow-drive.eds")
        for axis in data["drives"]["axes"]:
            if "dcf" in axis:
                axis["dcf"] = str(example.parent / axis["dcf"])
    except (OSError, KeyError, TypeError, AttributeError, yaml.YAMLError):
        return []
    return [yaml.safe_dump(data, sort_keys=False) + "# every drives.defaults key on each axis\n"]


def _type_text(k: Key) -> str:
    if k.kind in ("array", "vector", "range"):
        if k.kind == "range":
            return "[low, high]"
        shape = k.shape or ()
        if len(shape) == 1:
            return "list of numbers" if shape[0] == -1 else f"{shape[0]} numbers"
        return " x ".join("N" if s == -1 else str(s) for s in shape) + " numbers"
    return {"float": "number", "int": "integer", "bool": "true/false", "str": "string",
            "section": "mapping", "sections": "list of mappings", "raw": "see description"}[k.kind]


def _allowed_text(k: Key) -> str:
    parts = []
    if k.choices is not None:
        parts.append(" | ".join(f"`{c}`" for c in k.choices))
    b = k.bounds
    if "above" in b:
        parts.append(f"> {_num(b['above'])}")
    if "minval" in b:
        parts.append(f"≥ {_num(b['minval'])}")
    if "below" in b:
        parts.append(f"< {_num(b['below'])}")
    if "maxval" in b:
        parts.append(f"≤ {_num(b['maxval'])}")
    return ", ".join(parts)


def _default_of(k: Key, doc: FieldDoc | None) -> str:
    if k.guarded and not k.defaults:
        if doc is not None and doc.default and doc.default not in ("[]", "none"):
            return f"optional ({doc.default})"
        return "optional"
    if k.kind in ("section", "sections"):
        return "required" if k.defaults == ["required"] else "optional"
    if len(k.defaults) > 3:
        return "varies: " + ", ".join(k.defaults[:3]) + ", ..."
    return ", ".join(k.defaults)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


HEADER = """\
# Configuration reference

<!-- Generated by tools/config_reference.py from the configuration parsers (`make docs`);
do not edit by hand: tests/test_docs_config.py fails when this page differs from what it generates. -->

Every key a configuration file may hold, section by section, with its type, its default, the values
it accepts and its unit. The list is generated from the parsers themselves, so it is complete and
current. SI units throughout (m, rad, s, N, kg); a key that takes another unit says so in its
suffix (`_deg`, `_ms`, `_us`, `_hz`). A key path such as `drives.axes[].bus` names a key of every
entry of a list.

- **required**: the file must give it (a missing one stops start-up and `arrowd --check` with the
  file, the line and the key); **none**: absent by default (the description says what that means);
  **optional**: may be left out (a default in parentheses is the drivers' own).
- Unknown keys are errors, and so is a value of the wrong type, shape or range: every error names
  the file, the line, the key path and what was expected, e.g.
  `cell.yaml:27: robot.masses.platform_kg: must be above 0, got -9.2`.
- A top-level `include: OTHER.yaml` loads OTHER first and merges this file's mappings over it, key
  by key (lists and scalars replace). A bare name not next to the file is the shipped configuration
  of that name (`arrowd --print-config` lists them).
- What needs two sections is checked when the file loads (a home pose the arms cannot reach, a
  drive whose `max_force_n` is below `control.force_limit_n`, one axis per chain, ...).

"""


def _required_sections() -> set[str]:
    """The sections a file must have (``arrowd.config.SECTIONS``; empty if it is laid out otherwise)."""
    import arrowd.config as config

    table = getattr(config, "SECTIONS", {})
    try:
        return {name for name, entry in table.items() if entry[1] is True}
    except (TypeError, IndexError):
        return set()


def _ordered(keys: list[Key]) -> list[Key]:
    """Tree order: each key under its parent, siblings in the order they were first read."""
    index = {k.path: i for i, k in enumerate(keys)}

    def rank(path: str) -> list[int]:
        parts = path.split(".")
        return [index.get(".".join(parts[:n]).removesuffix("[]"), -1) for n in range(1, len(parts) + 1)]

    return sorted(keys, key=lambda k: rank(k.path))


def render(keys: dict[str, Key]) -> str:
    docs = Descriptions(_doc_files())
    required = _required_sections()
    sections: dict[str, list[Key]] = {}
    for k in keys.values():
        top = k.path.split(".", 1)[0].split("[", 1)[0]
        sections.setdefault(top, [])
        if k.path != top:
            sections[top].append(k)
    out = [HEADER]
    out.append("Sections: " + ", ".join(f"[`{s}`](#{s})" for s in sections) + ".\n")
    for top, ks in sections.items():
        need = "required" if top in required else "optional"
        out.append(f"\n## {top}\n\nThe `{top}` section ({need}).\n\n"
                   "| key | type | default | accepts | unit | description |\n"
                   "|---|---|---|---|---|---|\n")
        for k in _ordered(ks):
            doc = docs.find(k)
            rel = k.path[len(top) + 1:]
            out.append("| " + " | ".join(_cell(c) for c in (
                f"`{rel}`", _type_text(k), _default_of(k, doc), _allowed_text(k),
                _unit(k.path.rsplit(".", 1)[-1]), doc.comment if doc else "")) + " |\n")
    return "".join(out)


def generate() -> tuple[str, list[str]]:
    keys, warnings = collect()
    return render(keys), warnings


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with the page instead of writing it")
    ap.add_argument("--out", type=Path, default=PAGE)
    args = ap.parse_args(argv)
    text, warnings = generate()
    for w in warnings:
        print(f"config_reference: warning: {w}", file=sys.stderr)
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is not what tools/config_reference.py generates: run `make docs`",
                  file=sys.stderr)
            return 1
        return 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
