"""The injector's pacing, with no I/O: which control values to send when.

Lock-step: WINDOW rounds in flight ahead of each target, sent when its token appears and
topped up (in one evaluation) as its telemetry shows progress; a target that says it waits
for round k gets RESEND rounds from k again. Real-time: one window of control values per
target per period (:data:`RT_PERIOD`, the ticks of the period and one more, each evaluated at
its tick) on the drift-free schedule epoch + n period, missed periods skipped rather than
burst. Each method returns the messages to send as ``(agent, k, d)`` (0-based agent; d of
shape (span, p): the values of rounds k, k + 1, ..., up to ``wire.CTRL_SPAN_MAX`` of them,
so that a lock-step window of 1,024 rounds is 16 messages, not 1,024); a driver (the
injector process :class:`dat_mesh.procs.injector.Injector`, the simulated world) encodes each as
one Control and publishes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dat_mesh.protocol.wire import CTRL_SPAN_MAX, MAX_DIM
from dat_mesh.spec import injection as inj
from dat_mesh.spec.scenario import Scenario

WINDOW = 1024  # lock-step rounds sent ahead of each target (refilled at half)
RESEND = 64  # rounds re-sent when an agent says it waits for a control value
#: Real-time: a window of control values leaves every RT_PERIOD s (or every tick, if longer;
#: shorter where a window could not cover it: :func:`rt_period`).
#: One message per tick cost the injector, the agents and the supervisor a decode, a check and
#: a record each, 1,200 a second in a six-agent run at h = 5 ms.
RT_PERIOD = 0.05

#: (0-based agent, first round k, values of rounds k, k + 1, ...: (span, p))
Send = tuple[int, int, np.ndarray]


@dataclass
class PacingCore:
    """Control values of the scenario's injection plan, paced by the targets' progress."""

    sc: Scenario
    #: 1-based agents to serve (an ad hoc injection); None: every target of the plan
    only: list[int] | None = None
    sent_upto: dict[int, int] = field(init=False)  # rounds [0, sent_upto) sent, per target

    def __post_init__(self) -> None:
        self.plan = inj.resolve(self.sc)
        self.p = self.sc.signals.dim
        self.h = self.sc.run.dt
        self.K = self.sc.n_rounds
        targets = sorted({int(a) for r in self.plan for a in r.targets})
        if self.only is not None:
            targets = [a for a in targets if a + 1 in self.only] or [a - 1 for a in self.only]
        self.targets = targets  # 0-based
        self.sent_upto = {a: 0 for a in self.targets}
        #: lock-step: rounds per message (a window of WINDOW rounds is WINDOW / span messages)
        self.span = max(1, min(CTRL_SPAN_MAX, MAX_DIM // self.p))

    def values(self, a: int, k0: int, k1: int) -> np.ndarray:
        """Control input of agent a for rounds k0..k1-1: (k1 - k0, p)."""
        return inj.for_agent(self.plan, a, np.arange(k0, k1) * self.h, self.p)

    def _batch(self, a: int, k0: int, k1: int) -> list[Send]:
        """Rounds k0..k1-1 of agent a as messages of up to ``span`` rounds each."""
        vals = self.values(a, k0, k1)
        return [(a, k, vals[k - k0:k - k0 + self.span]) for k in range(k0, k1, self.span)]

    def top_up(self, a: int, k: int) -> list[Send]:
        """Rounds up to k + WINDOW of agent a, unless more than half a window is in flight."""
        if a not in self.sent_upto:
            return []
        lo = max(self.sent_upto[a], k)
        if lo - k >= WINDOW // 2:
            return []
        hi = min(self.K, k + WINDOW)
        if hi <= lo:
            return []
        self.sent_upto[a] = hi
        return self._batch(a, lo, hi)

    def resend(self, a: int, k: int) -> list[Send]:
        """Agent a waits for round k: RESEND rounds from k again, then the window."""
        if a not in self.sent_upto:
            return []
        hi = min(self.K, k + RESEND, self.sent_upto[a])
        out = self._batch(a, k, hi) if hi > k else []
        return out + self.top_up(a, k)

    def on_progress(self, a: int, k_next: int) -> list[Send]:
        """Telemetry says agent a computed every round before k_next."""
        return self.top_up(a, k_next)

    def on_token(self, a: int) -> list[Send]:
        """Agent a's token appeared (a start or a rejoin): its window (again)."""
        if a not in self.sent_upto:
            return []
        k0 = self.sent_upto[a] - WINDOW if self.sent_upto[a] else 0
        return self.resend(a, max(0, k0))

    # ------------------------------------------------------------ real time
    def window(self, t: float, span: int) -> list[tuple[int, int, np.ndarray]]:
        """Real-time: every target's control values for the ``span`` ticks from the one of run
        time t (the tick due at t: a time a hair before k h, as a clock's arithmetic gives
        for the period's start, counts as tick k, else the window ends a tick short of the
        next one), each evaluated at its tick's time: ``(agent, k0, (span, p))``."""
        k0 = math.floor(max(t, 0.0) / self.h + TICK_EPS)
        return [(a, k0, self.values(a, k0, k0 + span)) for a in self.targets]


#: A time this close below k h (in ticks) is tick k (the real-time core's rule too).
TICK_EPS = 1e-6


def rt_period(h: float) -> float:
    """Real-time: how often a window of control values leaves at step h: RT_PERIOD, or every
    tick if longer, and short enough that a window (the period's ticks and one more, at most
    ``wire.CTRL_SPAN_MAX``) covers every tick of the period: at h = 1 ms a 50 ms period
    left 18 ticks of each 50 on the last value held."""
    return min(max(RT_PERIOD, h), (CTRL_SPAN_MAX - 1) * h)


def rt_span(period: float, h: float) -> int:
    """Real-time: the ticks one control message covers when one leaves every ``period`` s:
    the period's ticks and one more (the next message may be late by a tick)."""
    return min(CTRL_SPAN_MAX, max(1, round(period / h)) + 1)


def next_period(n: int, t: float, period: float) -> int:
    """Real-time: the period to send next after period n was sent at run time t: n + 1, or
    the first one still to come when the sender was late (skipped, not burst)."""
    return max(n + 1, int(t / period) + 1)
