"""Samples uploaded in pieces: a sampled trajectory longer than one request line.

``upload {samples: CHUNK}`` opens an upload and answers its token;
``upload {upload: TOKEN, samples: CHUNK}`` appends to it; ``run {upload: TOKEN, ...}`` takes it
whole (and closes it).  Each chunk is checked when it arrives
(``arrowd.trajectory.parse.params_to_columns``), the whole when it runs.  Bounded: at most
``max_samples`` per upload, ``max_open`` uploads at once, and an upload not touched for ``idle_s``
is dropped.
"""

from __future__ import annotations

import secrets
import threading
import time

import numpy as np


class UploadError(ValueError):
    """A refused chunk or token (the message says which and why)."""


class Uploads:
    def __init__(self, max_samples: int, max_open: int = 4, idle_s: float = 120.0,
                 clock=time.monotonic):
        self.max_samples = int(max_samples)
        self.max_open = int(max_open)
        self.idle_s = float(idle_s)
        self.clock = clock
        self._open: dict[str, dict] = {}
        self._lock = threading.Lock()

    def _expire(self) -> None:
        now = self.clock()
        for token in [k for k, u in self._open.items() if now - u["touched"] > self.idle_s]:
            del self._open[token]

    def append(self, token: str | None, cols: dict[str, np.ndarray]) -> tuple[str, int]:
        """Add checked columns to upload ``token`` (None: a new upload); (token, samples so far)."""
        n_new = len(cols["t"])
        with self._lock:
            self._expire()
            if token is None:
                if len(self._open) >= self.max_open:
                    raise UploadError(f"{self.max_open} uploads are open already (each is dropped "
                                      f"{self.idle_s:g} s after its last chunk)")
                token = secrets.token_hex(8)
                self._open[token] = {"chunks": [], "n": 0, "columns": sorted(cols),
                                     "touched": self.clock()}
            up = self._open.get(token)
            if up is None:
                raise UploadError(f"no open upload {token!r} (unknown, used, or idle for "
                                  f"{self.idle_s:g} s)")
            if sorted(cols) != up["columns"]:
                raise UploadError(f"upload {token}: this chunk has columns "
                                  f"{','.join(sorted(cols))}, the first had "
                                  f"{','.join(up['columns'])}")
            if up["n"] + n_new > self.max_samples:
                del self._open[token]
                raise UploadError(f"upload {token}: more than {self.max_samples} samples (the "
                                  f"limit): dropped")
            up["chunks"].append(cols)
            up["n"] += n_new
            up["touched"] = self.clock()
            return token, up["n"]

    def count(self, token: str | None) -> int:
        """Samples in upload ``token`` so far (0 for a new or unknown one)."""
        with self._lock:
            up = self._open.get(token) if token is not None else None
            return 0 if up is None else up["n"]

    def take(self, token: str) -> dict[str, np.ndarray]:
        """The whole upload's columns, joined; the upload is closed."""
        with self._lock:
            self._expire()
            up = self._open.pop(token, None)
        if up is None:
            raise UploadError(f"no open upload {token!r} (unknown, used, or idle for "
                              f"{self.idle_s:g} s)")
        return {k: np.concatenate([c[k] for c in up["chunks"]]) for k in up["columns"]}
