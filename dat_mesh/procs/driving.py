"""The lock-step drive loop that an agent and an agent host share: their engine is polled by
whichever thread holds the lock (a delivery thread as a message arrives, or the event loop at
the engine's deadline), and the loop sleeps until a delivery thread moves the deadline
earlier or an action ends the lock-step part of the run. A real-time loop sleeps to its tick
with :func:`sleep_until` (precise to ~0.1 ms, where the loop's own timer is not)."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Protocol

from dat_mesh.engine.lockstep import INFINITY
from dat_mesh.procs.inbox import Combining


class Deadlined(Protocol):
    """An engine with a monotonic deadline for its next poll."""

    @property
    def deadline(self) -> float: ...


class LockstepDriving(Combining):
    """``_drive`` (the subclass's: poll the engine, carry out its actions, set ``_end`` to
    an action that ends the loop) run from the delivery threads while ``_driving``; the loop
    itself (:meth:`_drive_lockstep`) re-arms its timer at the engine's deadline."""

    _driving: bool
    _end: object | None
    _armed: float
    _loop: asyncio.AbstractEventLoop | None
    _loop_thread: int | None
    _waiter: asyncio.Future | None
    stop_requested: asyncio.Event

    def _init_driving(self) -> None:
        self._driving = False  # the delivery threads poll the engine (the loop is on)
        self._end = None  # the action that ends the lock-step loop
        self._armed = INFINITY  # the deadline the loop's timer is set for
        self._loop = None
        self._loop_thread = None
        self._waiter = None  # what message handlers wake

    def _drive(self) -> None:
        raise NotImplementedError

    async def _drive_lockstep(self, core: Deadlined, precise: bool = False) -> object | None:
        """Drive until an action ends the loop (returned) or a stop is asked (None).
        ``precise`` (a real-time host): the loop sleeps to each deadline with
        :func:`sleep_until`, since its own timer wakes up to 1 ms late (at h = 1 ms a round
        going on at its receive deadline became a catch-up); a message arriving meanwhile is
        driven by its delivery thread all the same."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        with self._locked():
            self._end = None
            self._driving = True
        try:
            while not self.stop_requested.is_set():
                with self._locked():
                    if self._driving:
                        self._drive()
                    end = self._end
                    self._armed = core.deadline
                    timeout = core.deadline - time.monotonic()
                if end is not None:
                    return end
                if precise:  # a stop is seen within STOP_CHECK, whatever the deadline
                    await sleep_until(min(self._armed, time.monotonic() + STOP_CHECK))
                else:
                    await self._sleep_until_woken(max(0.0, timeout))
            return None
        finally:
            with self._locked():
                self._driving = False

    def _rearm(self, core: Deadlined) -> None:
        """After a drive (lock held): the loop ends, or re-arms its timer, once."""
        if self._end is not None or core.deadline < self._armed:
            self._armed = core.deadline
            self._wake_loop()

    def _progress(self) -> None:
        """An input the engine accepted: drive it (lock held), or wake a loop that waits."""
        if self._driving:
            self._drive()
        elif self._loop is None or threading.get_ident() == self._loop_thread:
            self._wake()

    async def _sleep_until_woken(self, timeout: float) -> None:
        """Wait for a message handler's wake-up or the timeout, without a task per wait."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._waiter = fut
        handle = loop.call_later(min(timeout, 3600.0), _resolve, fut)
        try:
            await fut
        finally:
            handle.cancel()
            self._waiter = None

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def _wake_loop(self) -> None:
        """Wake the loop's wait from any thread; on the loop itself, the wait it is about to
        begin (a lock release on the loop may run the inbox, which may move the deadline)."""
        if self._loop is None:
            self._wake()
            return
        try:
            self._loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # the loop is closed: the run is over
            pass


#: real-time: the asyncio sleep ends this long before a tick's deadline and a blocking sleep
#: takes the rest [s]. The loop's timer waits in whole milliseconds (epoll rounds the timeout
#: up), so an asyncio sleep alone wakes up to 1 ms late; time.sleep is precise to ~0.1 ms and
#: holds the loop at most this long (what arrives meanwhile is taken just before the tick).
RT_NAP = 0.0015
#: real-time: the collector's first-generation threshold while ticking (700 by default: a
#: young collection every few ticks; the setup is frozen out of the collector's sight).
RT_GC_THRESHOLD = 20_000
#: real-time: the longest precise sleep, so that a stop (which does not wake it) is seen [s]
STOP_CHECK = 0.1


async def sleep_until(deadline: float) -> None:
    """Sleep until ``deadline`` on the monotonic clock: asyncio until RT_NAP before it, then a
    precise blocking nap, then one pass of the loop for what arrived meanwhile."""
    wait = deadline - time.monotonic()
    if wait > RT_NAP:
        await asyncio.sleep(wait - RT_NAP)
        wait = deadline - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    await asyncio.sleep(0)


def _resolve(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)
