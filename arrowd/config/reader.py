"""A YAML reader that checks values where they are read and names file, line and key path.

Every mapping read from YAML remembers the line of each key, so an error reads like
``config/arrow.yaml:42: control.l1.lambda: must be above 0, got -3``.  Keys nobody read are
refused by :meth:`Section.check_unused` (a typo such as ``kd_gian`` stops start-up).
"""

from __future__ import annotations

import difflib
import math
import re
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import yaml

from arrowd.errors import ConfigError
from arrowd.shipped import resolve

_REQUIRED = object()


class _LineDict(dict):
    """A dict that remembers the YAML line (1-based) of each key and of itself."""

    key_lines: dict
    line: int | None = None


class _LineList(list):
    line: int | None = None
    item_lines: list


class _Loader(yaml.SafeLoader):
    pass


# YAML 1.2 floats such as 1.0e6 and 1e-4 (PyYAML's 1.1 resolver reads them as strings)
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _construct_mapping(loader: _Loader, node: yaml.MappingNode) -> _LineDict:
    loader.flatten_mapping(node)
    out = _LineDict()
    out.key_lines = {}
    out.key_sources = {}
    out.source = loader.name
    out.line = node.start_mark.line + 1
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in out:
            raise ConfigError(f"{loader.name}:{key_node.start_mark.line + 1}: duplicate key {key!r}")
        out[key] = loader.construct_object(value_node, deep=True)
        out.key_lines[key] = key_node.start_mark.line + 1
    return out


def _construct_sequence(loader: _Loader, node: yaml.SequenceNode) -> _LineList:
    out = _LineList(loader.construct_object(child, deep=True) for child in node.value)
    out.line = node.start_mark.line + 1
    out.item_lines = [child.start_mark.line + 1 for child in node.value]
    return out


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)


class _CLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """:class:`_Loader`'s resolvers and constructors on libyaml's parser (PyYAML's compiled one)."""

    yaml_implicit_resolvers = _Loader.yaml_implicit_resolvers
    yaml_constructors = _Loader.yaml_constructors


def load_yaml(path: str | Path, _depth: int = 0) -> "Section":
    """Read a YAML file into a root :class:`Section`; syntax errors name file and line.

    A top-level ``include: OTHER.yaml`` (relative to this file; a bare name that is not there is
    the shipped configuration of that name, :func:`arrowd.shipped.resolve`) loads OTHER first; this file's
    mappings are merged over it key by key (lists and scalars replace), and every error still names
    the file and line the value came from.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read configuration: {exc.strerror}") from exc
    root = parse_yaml(text, str(path))
    data = root._data
    if "include" in data:
        inc = data.pop("include")
        line = data.key_lines.pop("include", None)
        if not isinstance(inc, str):
            raise ConfigError(f"{path}:{line}: include: expected a file name, got {_fmt(inc)}")
        if _depth > 4:
            raise ConfigError(f"{path}:{line}: include: nested too deeply")
        found = resolve(inc, path)
        if found is None:
            raise ConfigError(f"{path}:{line}: include: no such file {inc!r} (neither next to this file "
                              "nor a shipped configuration)")
        base = load_yaml(found, _depth + 1)._data
        data = _merge(base, data)
        root = Section(data, "", str(path))
    return root


def _merge(base: dict, over: dict) -> dict:
    out = _LineDict(base)
    out.key_lines = dict(base.key_lines)
    out.key_sources = {k: base.key_sources.get(k, base.source) for k in base}
    out.source = base.source
    out.line = base.line
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            out[k] = _merge(base[k], v)
        else:
            out[k] = v
        out.key_lines[k] = over.key_lines.get(k)
        out.key_sources[k] = over.source
    return out


def load_yaml_data(text: str, source: str = "<string>", *, compiled: bool = False):
    """Parse YAML text into plain data whose mappings and lists remember their lines (the
    ``Section`` getters read them); syntax errors and duplicate keys are ConfigErrors naming the
    line.  ``compiled``: parsed by libyaml (a long trajectory file), a syntax error then found again by
    the Python parser, so that its message is the same either way."""
    loader = (_CLoader if compiled else _Loader)(text)
    loader.name = source
    try:
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        if compiled:
            return load_yaml_data(text, source)
        mark = getattr(exc, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark is not None else source
        raise ConfigError(f"{where}: not valid YAML: {getattr(exc, 'problem', exc)}") from exc
    finally:
        loader.dispose()


def parse_yaml(text: str, source: str = "<string>") -> "Section":
    data = load_yaml_data(text, source)
    if data is None:
        data = _LineDict()
        data.key_lines = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections")
    return Section(data, "", source)


def _fmt(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class Section:
    """A mapping of the configuration with typed, bounded getters.

    Each getter takes the key, an optional default and bounds; it raises :class:`ConfigError` naming
    the file, the line, the full key path and what was expected.
    """

    def __init__(self, data: dict, path: str, source: str, line: int | None = None):
        self._data = data
        self._path = path
        self._source = source
        self._line = line if line is not None else getattr(data, "line", None)
        self._used: set = set()

    # ---------------------------------------------------------------- plumbing
    @property
    def path(self) -> str:
        return self._path

    @property
    def source(self) -> str:
        return self._source

    def key_path(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self._path}[{key}]"
        return f"{self._path}.{key}" if self._path else str(key)

    def file_of(self, key: str | None = None) -> str:
        """The file a key (or this section) was read from (differs from ``source`` with include)."""
        source = getattr(self._data, "source", None) or self._source
        if key is not None:
            source = getattr(self._data, "key_sources", {}).get(key, source)
        return source

    def where(self, key: str | None = None) -> str:
        line = None
        source = getattr(self._data, "source", None) or self._source
        if key is not None:
            line = getattr(self._data, "key_lines", {}).get(key)
            source = getattr(self._data, "key_sources", {}).get(key, source)
        if line is None:
            line = self._line
        return f"{source}:{line}" if line else source

    def error(self, key: str | None, message: str) -> ConfigError:
        name = self.key_path(key) if key is not None else (self._path or "<top>")
        return ConfigError(f"{self.where(key)}: {name}: {message}")

    def has(self, key: str) -> bool:
        return key in self._data

    def keys(self) -> list:
        return list(self._data.keys())

    def _get(self, key: str, default: Any) -> Any:
        if key in self._data:
            self._used.add(key)
            return self._data[key]
        if default is _REQUIRED:
            unused = [str(k) for k in self._data if k not in self._used]
            near = [k for k in unused if k.startswith(key) or key.startswith(k)] or \
                difflib.get_close_matches(key, unused, n=1, cutoff=0.6)
            hint = f" (found {near[0]!r}: a typo?)" if near else ""
            raise ConfigError(f"{self.where()}: {self.key_path(key)}: missing required key {key!r}{hint}")
        return default

    def check_unused(self) -> None:
        """Refuse keys that no getter read (typos, leftovers)."""
        for key in self._data:
            if key not in self._used:
                raise self.error(key, "unknown key (not valid in this section)")

    # ---------------------------------------------------------------- scalars
    def float(self, key: str, default: Any = _REQUIRED, *, above: float | None = None,
              below: float | None = None, minval: float | None = None,
              maxval: float | None = None) -> float:
        value = self._get(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number, got {_fmt(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {value}")
        _check_bounds(self, key, value, above, below, minval, maxval)
        return value

    def int(self, key: str, default: Any = _REQUIRED, *, minval: int | None = None,
            maxval: int | None = None, above: int | None = None) -> int:
        value = self._get(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {_fmt(value)}")
        _check_bounds(self, key, value, above, None, minval, maxval)
        return int(value)

    def bool(self, key: str, default: Any = _REQUIRED) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {_fmt(value)}")
        return value

    def str(self, key: str, default: Any = _REQUIRED, *, choices: Iterable[str] | None = None) -> str:
        value = self._get(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {_fmt(value)}")
        if choices is not None:
            choices = list(choices)
            if value not in choices:
                raise self.error(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    # ---------------------------------------------------------------- arrays
    def array(self, key: str, shape: Sequence[int], default: Any = _REQUIRED, *,
              above: float | None = None, minval: float | None = None,
              maxval: float | None = None) -> np.ndarray:
        """A float64 array of exactly ``shape`` (nested YAML lists); -1 in shape means any length."""
        value = self._get(key, default)
        if value is default and default is not _REQUIRED:
            return np.array(default, dtype=float) if default is not None else None  # type: ignore
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(key, f"expected numbers of shape {_shape_text(shape)}, "
                                  f"got {_fmt(value)}") from None
        if arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape)):
            raise self.error(key, f"expected shape {_shape_text(shape)}, got shape "
                                  f"{_shape_text(arr.shape)}: {_fmt(value)}")
        if not np.all(np.isfinite(arr)):
            raise self.error(key, f"expected finite numbers, got {_fmt(value)}")
        for v in arr.ravel():
            _check_bounds(self, key, float(v), above, None, minval, maxval)
        return arr

    def vector(self, key: str, n: int, default: Any = _REQUIRED, **bounds) -> np.ndarray:
        return self.array(key, (n,), default, **bounds)

    def range(self, key: str, default: Any = _REQUIRED) -> tuple[float, float]:
        """A ``[low, high]`` pair with low < high."""
        arr = self.array(key, (2,), default)
        if not arr[0] < arr[1]:
            raise self.error(key, f"expected [low, high] with low < high, got {arr.tolist()}")
        return float(arr[0]), float(arr[1])

    # ---------------------------------------------------------------- nesting
    def section(self, key: str, default: Any = _REQUIRED) -> "Section":
        value = self._get(key, default)
        if value is default and default is not _REQUIRED:
            value = _LineDict()
            value.key_lines = {}
        if not isinstance(value, dict):
            raise self.error(key, f"expected a mapping, got {_fmt(value)}")
        line = getattr(self._data, "key_lines", {}).get(key)
        return Section(value, self.key_path(key), self._source, getattr(value, "line", None) or line)

    def sections(self, key: str, default: Any = _REQUIRED, *, min_len: int = 0) -> list["Section"]:
        """A list of mappings."""
        value = self._get(key, default)
        if value is default and default is not _REQUIRED:
            value = []
        if not isinstance(value, list):
            raise self.error(key, f"expected a list of mappings, got {_fmt(value)}")
        if len(value) < min_len:
            raise self.error(key, f"expected at least {min_len} entries, got {len(value)}")
        out = []
        lines = getattr(value, "item_lines", [None] * len(value))
        for i, item in enumerate(value):
            path = f"{self.key_path(key)}[{i}]"
            if not isinstance(item, dict):
                raise ConfigError(f"{self._source}:{lines[i]}: {path}: expected a mapping, got {_fmt(item)}")
            out.append(Section(item, path, self._source, getattr(item, "line", None) or lines[i]))
        return out

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        return self._get(key, default)


def _shape_text(shape: Sequence[int]) -> str:
    return "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _check_bounds(sec: Section, key: str, value: float, above, below, minval, maxval) -> None:
    if above is not None and not value > above:
        raise sec.error(key, f"must be above {above}, got {value}")
    if below is not None and not value < below:
        raise sec.error(key, f"must be below {below}, got {value}")
    if minval is not None and value < minval:
        raise sec.error(key, f"must be at least {minval}, got {value}")
    if maxval is not None and value > maxval:
        raise sec.error(key, f"must be at most {maxval}, got {value}")
