"""Tick lateness of a real-time loop (an agent's, an agent host's), bounded in memory."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np


@dataclass
class Lateness:
    """Tick lateness of the real-time loop [s]: how long after its due time a step ran.

    Bounded, so that a soak of hours holds no more than WINDOW samples: percentiles are over
    the last WINDOW ticks (all of them in runs shorter than that), ``p99_recent`` over the
    last RECENT (what a soak plots to see drift); ticks, max and mean over the whole run.
    """

    WINDOW: ClassVar[int] = 20_000
    RECENT: ClassVar[int] = 1_000
    samples: deque[float] = field(default_factory=lambda: deque(maxlen=Lateness.WINDOW))
    catchup_steps: int = 0
    ticks: int = 0
    total: float = 0.0
    worst: float = 0.0

    def add(self, late: float) -> None:
        self.samples.append(late)
        self.ticks += 1
        self.total += late
        self.worst = max(self.worst, late)

    def stats(self) -> dict[str, float]:
        if not self.samples:
            return {}
        a = np.asarray(self.samples)
        recent = a[-self.RECENT:]
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": self.worst, "mean": self.total / self.ticks, "ticks": float(self.ticks),
                "catchup_steps": float(self.catchup_steps),
                "p99_recent": float(np.percentile(recent, 99))}
