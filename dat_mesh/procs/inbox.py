"""The hand-over between zenoh's delivery threads and the rest of a process (an agent or an
agent host): work for the core is queued and run under one lock by whichever thread holds it."""

from __future__ import annotations

import contextlib
import threading
from collections import deque
from collections.abc import Iterator


class Combining:
    """``_inbox`` of ``(fn, a, b, c)`` calls and the ``_lock`` they run under.

    A delivery thread that finds the lock taken leaves its call in the inbox; the holder runs
    it before letting go (it checks again after releasing, so nothing is left behind)."""

    _lock: threading.Lock
    _inbox: deque[tuple]

    def _combine(self) -> None:
        """Take the inbox in if the lock is free; else its holder does before letting go."""
        inbox, lock = self._inbox, self._lock
        while inbox:
            if not lock.acquire(blocking=False):
                return
            try:
                while inbox:
                    fn, a, b, c = inbox.popleft()
                    fn(a, b, c)
            finally:
                lock.release()

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """The lock, and on release whatever the delivery threads left meanwhile."""
        with self._lock:
            yield
        self._combine()
