"""A JSON-RPC request as a handler sees it: typed getters that raise InvalidParams naming the parameter.

Like Klipper's ``WebRequest``: ``req.float("duration", above=0)``, ``req.str("name", choices=...)``,
``req.pose("pose")``.  Each getter takes an optional default (``None`` is a valid default); without
one the parameter is required.  ``req.check_unused()`` refuses parameters no getter read (the server
calls it before the handler when the method was registered with ``params=``).
"""

from __future__ import annotations

import math
from typing import Any, Iterable

from arrowd.server.errors import InvalidParams

_REQUIRED = object()


def _fmt(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: Any) -> bool:
    """A number that is a finite float (an int too large for a float is not)."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


class Request:
    """One call: ``method``, ``params`` (a dict), ``id`` (None for a notification) and the
    ``connection`` it came on (used by ``subscribe``)."""

    def __init__(self, method: str, params: dict | None, id: Any = None, connection: Any = None):
        self.method = method
        self.params: dict = dict(params or {})
        self.id = id
        self.connection = connection
        self._used: set[str] = set()

    # ------------------------------------------------------------ plumbing
    def has(self, name: str) -> bool:
        return name in self.params

    def _get(self, name: str, default: Any) -> Any:
        if name in self.params:
            self._used.add(name)
            return self.params[name]
        if default is _REQUIRED:
            raise InvalidParams(f"missing parameter {name!r}", name)
        return default

    def error(self, name: str, message: str) -> InvalidParams:
        return InvalidParams(f"parameter {name!r}: {message}", name)

    def check_unused(self) -> None:
        """Refuse every parameter no getter read."""
        unknown = [k for k in self.params if k not in self._used]
        if unknown:
            raise InvalidParams(f"unknown parameter {unknown[0]!r} for method {self.method!r}", unknown[0])

    def check_allowed(self, allowed: Iterable[str]) -> None:
        allowed = set(allowed)
        for k in self.params:
            if k not in allowed:
                expected = ", ".join(sorted(allowed)) or "none"
                raise InvalidParams(f"unknown parameter {k!r} for method {self.method!r} "
                                    f"(expected: {expected})", k)

    # ------------------------------------------------------------ scalars
    def float(self, name: str, default: Any = _REQUIRED, *, above: float | None = None,
              below: float | None = None, minval: float | None = None,
              maxval: float | None = None) -> float:
        value = self._get(name, default)
        if name not in self.params:
            return value
        if not _is_number(value):
            raise self.error(name, f"expected a number, got {_fmt(value)}")
        if not _finite(value):
            raise self.error(name, f"expected a finite number, got {_fmt(value)}")
        value = float(value)
        self._bounds(name, value, above, below, minval, maxval)
        return value

    def int(self, name: str, default: Any = _REQUIRED, *, minval: int | None = None,
            maxval: int | None = None) -> int:
        value = self._get(name, default)
        if name not in self.params:
            return value
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {_fmt(value)}")
        self._bounds(name, value, None, None, minval, maxval)
        return value

    def bool(self, name: str, default: Any = _REQUIRED) -> bool:
        value = self._get(name, default)
        if name not in self.params:
            return value
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {_fmt(value)}")
        return value

    def str(self, name: str, default: Any = _REQUIRED, *, choices: Iterable[str] | None = None) -> str:
        value = self._get(name, default)
        if name not in self.params:
            return value
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {_fmt(value)}")
        if choices is not None:
            choices = list(choices)
            if value not in choices:
                raise self.error(name, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    # ------------------------------------------------------------ containers
    def floats(self, name: str, n: int | None = None, default: Any = _REQUIRED) -> list[float]:
        """A list of finite numbers (exactly ``n`` of them when given)."""
        value = self._get(name, default)
        if name not in self.params:
            return value
        if not isinstance(value, list):
            raise self.error(name, f"expected a list of numbers, got {_fmt(value)}")
        if n is not None and len(value) != n:
            raise self.error(name, f"expected {n} numbers, got {len(value)}")
        out = []
        for i, v in enumerate(value):
            if not _is_number(v) or not _finite(v):
                raise self.error(name, f"element {i} must be a finite number, got {_fmt(v)}")
            out.append(float(v))
        return out

    def pose(self, name: str = "pose", default: Any = _REQUIRED) -> list[float]:
        """A pose [x, y, z, theta] in m and rad."""
        return self.floats(name, 4, default)

    def list(self, name: str, default: Any = _REQUIRED) -> list:
        value = self._get(name, default)
        if name in self.params and not isinstance(value, list):
            raise self.error(name, f"expected a list, got {_fmt(value)}")
        return value

    def dict(self, name: str, default: Any = _REQUIRED) -> dict:
        value = self._get(name, default)
        if name in self.params and not isinstance(value, dict):
            raise self.error(name, f"expected an object, got {_fmt(value)}")
        return value

    def raw(self, name: str, default: Any = _REQUIRED) -> Any:
        return self._get(name, default)

    def _bounds(self, name, value, above, below, minval, maxval) -> None:
        if above is not None and not value > above:
            raise self.error(name, f"must be above {above}, got {value}")
        if below is not None and not value < below:
            raise self.error(name, f"must be below {below}, got {value}")
        if minval is not None and value < minval:
            raise self.error(name, f"must be at least {minval}, got {value}")
        if maxval is not None and value > maxval:
            raise self.error(name, f"must be at most {maxval}, got {value}")
