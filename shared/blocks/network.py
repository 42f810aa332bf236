"""Modelled network link for model-in-the-loop runs: dead time, jitter and loss.

A message sent at ``t`` arrives at ``t + delay + jitter·N(0,1)`` (truncated at zero) unless it is
lost. Out-of-order arrivals are resolved by the receiver keeping the newest sample time, as the
services do with ``seq``. Seeded; no clock: the runner hands it virtual time.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class DelayLine:
    """One direction of a link. Its only mutable state is the in-flight queue and the RNG."""

    delay: float
    jitter: float
    loss: float
    rng: np.random.Generator
    _queue: list[tuple[float, int, Any]] = field(default_factory=list)
    _n: int = 0
    sent: int = 0
    lost: int = 0

    def send(self, t: float, message: Any) -> None:
        self.sent += 1
        if self.loss > 0.0 and self.rng.random() < self.loss:
            self.lost += 1
            return
        d = self.delay
        if self.jitter > 0.0:
            d = max(0.0, d + self.jitter * float(self.rng.standard_normal()))
        heapq.heappush(self._queue, (t + d, self._n, message))
        self._n += 1

    def receive(self, t: float) -> list[Any]:
        """Every message that has arrived by ``t``, in arrival order."""
        return [message for _, message in self.receive_timed(t)]

    def receive_timed(self, t: float) -> list[tuple[float, Any]]:
        """Every (arrival time, message) that has arrived by ``t``, in arrival order."""
        out = []
        while self._queue and self._queue[0][0] <= t + 1e-12:
            arrival, _, message = heapq.heappop(self._queue)
            out.append((arrival, message))
        return out
