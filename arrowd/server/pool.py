"""The handler threads of the command socket: a pool that serves its clients in turn.

A plain ``ThreadPoolExecutor`` is one FIFO for everybody: a client that pipelines a thousand
requests puts them all ahead of the next client's one.  Here every client (any hashable key) has
its own queue and the workers take one job from each client in round robin, so a client waits
behind at most one job of each other client.  ``submit`` never blocks; ``shutdown`` drops what has
not started.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Any, Callable, Hashable

log = logging.getLogger("arrowd.server")


class FairPool:
    """``workers`` threads named ``{name}-N``; ``submit(key, fn, *args)`` queues ``fn(*args)``."""

    def __init__(self, workers: int, name: str):
        if workers < 1:
            raise ValueError(f"a pool needs at least one worker, got {workers}")
        self._queues: dict[Hashable, collections.deque] = {}
        self._turns: collections.deque[Hashable] = collections.deque()   # keys with queued jobs
        self._cv = threading.Condition()
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True)
                         for i in range(workers)]
        for t in self._threads:
            t.start()

    @property
    def threads(self) -> list[threading.Thread]:
        return list(self._threads)

    def submit(self, key: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` for ``key``; raises RuntimeError after :meth:`shutdown`."""
        with self._cv:
            if self._closed:
                raise RuntimeError("the pool is shut down")
            q = self._queues.get(key)
            if q is None:
                q = self._queues[key] = collections.deque()
                self._turns.append(key)
            q.append((fn, args))
            self._cv.notify()

    def queued(self) -> int:
        with self._cv:
            return sum(len(q) for q in self._queues.values())

    def shutdown(self) -> None:
        """Stop taking jobs; queued ones are dropped, running ones finish in their threads."""
        with self._cv:
            self._closed = True
            self._queues.clear()
            self._turns.clear()
            self._cv.notify_all()

    def _take(self):
        with self._cv:
            while not self._turns:
                if self._closed:
                    return None
                self._cv.wait()
            key = self._turns.popleft()
            q = self._queues[key]
            job = q.popleft()
            if q:
                self._turns.append(key)      # its next job waits for everybody else's turn
            else:
                del self._queues[key]
            return job

    def _work(self) -> None:
        while True:
            job = self._take()
            if job is None:
                return
            fn, args = job
            try:
                fn(*args)
            except BaseException:  # noqa: BLE001 - a job's failure never ends a worker
                log.exception("a command socket job failed")
