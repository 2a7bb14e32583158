"""The ``tune`` section: what ``arrow-tune`` searches (``parameters``) and the plants every trial
must survive (``variations``); docs/tuning.md.

A parameter or a variation names a key of this configuration by its dotted path, with ``[i]`` for
one element of a vector (``control.extended_l1_friction.xi[4]``).  The section checks its own keys
here; :func:`check_paths` checks that every path is a key the configuration accepts, with a value
of the right kind, by building the configuration with it (a typo is refused naming the path, as
every unknown key is).  :func:`apply_overrides` is the one way a trial's values enter a config.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from typing import Any, Callable

from arrowd.config.reader import Section, _LineDict
from arrowd.errors import ConfigError

_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+(\[[0-9]+\])?$")


@dataclass(frozen=True)
class Parameter:
    """One searched value: ``path`` in [``low``, ``high``], on a log scale when ``log``."""

    path: str                      #: the dotted key path searched
    low: float                     #: the smallest value a trial takes
    high: float                    #: the largest value a trial takes
    log: bool = False              #: sample on a log scale (low above 0)
    step: float | None = None      #: a grid step (not with log)


@dataclass(frozen=True)
class TuneConfig:
    #: key path -> its range: what a trial sets (any numeric key of this configuration)
    parameters: tuple[Parameter, ...]
    #: plants every trial must survive besides the nominal one: each a mapping key path -> value
    #: (any key of this configuration)
    variations: tuple[dict, ...] = ()


def _check_path(sec: Section, key: str) -> str:
    if not isinstance(key, str) or not _PATH.match(key):
        raise sec.error(key, "expected a dotted key path such as control.l1.lambda or "
                             "control.extended_l1.xi[2]")
    if key.split(".")[0] == "tune":
        raise sec.error(key, "the tune section cannot tune itself")
    return key


def parse_tune(sec: Section) -> TuneConfig:
    ps = sec.section("parameters")  # parameters
    params = []
    for key in ps.keys():
        path = _check_path(ps, key)
        p = ps.section(key)
        low = p.float("low")
        high = p.float("high")
        log = p.bool("log", False)
        step = p.float("step", None, above=0.0)
        p.check_unused()
        if not low < high:
            raise p.error("high", f"must be above low ({low:g}), got {high:g}")
        if log and low <= 0.0:
            raise p.error("low", f"must be above 0 with log: true, got {low:g}")
        if log and step is not None:
            raise p.error("step", "cannot be given with log: true")
        params.append(Parameter(path, low, high, log, step))
    if not params:
        raise ps.error(None, "expected at least one parameter")
    variations = []
    for v in sec.sections("variations", None):  # variations
        values = {}
        for key in v.keys():
            path = _check_path(v, key)
            value = v.raw(key)
            if isinstance(value, bool) or not isinstance(value, (int, float, str, list)):
                raise v.error(key, f"expected a number, a string or a list, got {value!r}")
            values[path] = value
        if not values:
            raise v.error(None, "expected at least one key")
        variations.append(values)
    sec.check_unused()
    return TuneConfig(tuple(params), tuple(variations))


def _split(path: str) -> tuple[list[str], int | None]:
    m = re.match(r"^(.*?)(?:\[([0-9]+)\])?$", path)
    return m.group(1).split("."), (int(m.group(2)) if m.group(2) is not None else None)


def _new_map() -> _LineDict:
    d = _LineDict()
    d.key_lines = {}
    return d


def apply_overrides(data: dict, overrides: dict) -> dict:
    """A copy of the configuration's data (a root :class:`Section`'s mapping) with each
    ``path -> value`` of ``overrides`` set.  :raises KeyError: an indexed path whose vector the
    configuration does not give, or an index past its end (the message says which)."""
    out = copy.deepcopy(data)
    out.pop("tune", None)
    for path, value in overrides.items():
        keys, index = _split(path)
        node = out
        for k in keys[:-1]:
            if not isinstance(node.get(k), dict):
                node[k] = _new_map()
            node = node[k]
        leaf = keys[-1]
        if index is None:
            node[leaf] = value
            continue
        vec = node.get(leaf)
        if not isinstance(vec, list):
            raise KeyError(f"{path}: the configuration gives no vector {'.'.join(keys)} (give it "
                           f"whole to tune one element)")
        if index >= len(vec):
            raise KeyError(f"{path}: {'.'.join(keys)} has {len(vec)} elements")
        vec = list(vec)
        vec[index] = value
        node[leaf] = vec
    return out


def value_at(data: dict, path: str) -> Any:
    """The value the configuration's data gives ``path`` (None: not given)."""
    keys, index = _split(path)
    node: Any = data
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    if index is not None:
        return node[index] if isinstance(node, list) and index < len(node) else None
    return node


def check_paths(root: Section, tune: TuneConfig, build: Callable[[Section], Any]) -> None:
    """Every parameter (at its low and high values) and every variation builds a valid
    configuration; a ConfigError naming the tune key otherwise.  The parameters are tried all at
    once at each end (one key at a time only to name the one refused)."""
    sec = root.section("tune")
    psec = sec.section("parameters")
    vsecs = sec.sections("variations", None)

    def refusal(overrides: dict) -> str | None:
        try:
            build(Section(apply_overrides(root._data, overrides), "", root.source))
        except KeyError as exc:
            return str(exc.args[0])
        except ConfigError as exc:
            return f"not valid in the configuration: {exc}"
        return None

    for end in ("low", "high"):
        together = refusal({p.path: getattr(p, end) for p in tune.parameters})
        if together is None:
            continue
        for p in tune.parameters:
            why = refusal({p.path: getattr(p, end)})
            if why is not None:
                raise psec.error(p.path, why)
        raise psec.error(None, f"every parameter at its {end} value: {together}")
    for vs, v in zip(vsecs, tune.variations):
        why = refusal(v)
        if why is not None:
            raise vs.error(next(iter(v)), why)
