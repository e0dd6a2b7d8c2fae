"""A deterministic discrete-event loop with virtual time: seeded random delays and losses.

Its interface follows asyncio's event loop (``time()``, ``call_at``, ``call_later``,
``run_until``), but time is virtual and the queue is a heap driven by one seeded RNG, so a run
is reproducible per seed and a 10x5 run takes a fraction of a second instead of minutes of
wall-clock sleeping. Messages between modules go through :meth:`send`, which samples the
per-hop delay and the loss, and counts every hop as one message.
"""

from __future__ import annotations

import heapq
import random
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ca_env.runtime.protocol import PLAN


def _exponentials(seed: int, chunk: int = 1 << 14) -> Iterator[float]:
    """An endless stream of standard exponential draws, made by numpy a chunk at a time (the
    sense flood takes a few hundred per turn; one Python call each would be most of a run)."""
    gen = np.random.Generator(np.random.PCG64(seed))
    while True:
        yield from gen.standard_exponential(chunk).tolist()


class EventLoop:
    """Virtual-time event loop. ``delay_mean`` is the mean per-hop message delay (exponential)."""

    def __init__(self, seed: int, delay_mean: float = 1.0, loss: float = 0.0, hop_cost: int = 1) -> None:
        self.rng = random.Random(seed)
        self.exponential = _exponentials(seed)  # standard exponential draws: next(loop.exponential)
        self.now = 0.0
        self.delay_mean = delay_mean
        self.loss = loss
        self.hop_cost = hop_cost  # module messages per hop (2 between meta-module cells)
        self._heap: list[tuple[float, int, Callable[..., Any], tuple]] = []
        self._seq = 0
        self.messages = 0  # hops sent, lost ones included
        self.lost = 0
        self.by_kind: dict[int, int] = {}
        self.events = 0

    def time(self) -> float:
        return self.now

    def call_at(self, when: float, fn: Callable[..., Any], *args: Any) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (when, self._seq, fn, args))

    def call_later(self, delay: float, fn: Callable[..., Any], *args: Any) -> None:
        self.call_at(self.now + delay, fn, *args)

    def send(self, deliver: Callable[[tuple], Any], msg: tuple, hops: int = 1) -> None:
        """Send ``msg`` over ``hops`` face-to-face links (a relay), each hop a message with its
        own random delay; a lost hop loses the message. Relaying modules only forward, so the
        relay is delivered as one event at the sum of its hop delays."""
        hops = max(1, hops)
        if msg[0] >= PLAN:  # the meta-module cell protocol: hops are module hops already
            cost = hops
        else:
            cost = hops * self.hop_cost
        self.messages += cost
        kind = msg[0]
        self.by_kind[kind] = self.by_kind.get(kind, 0) + cost
        rng = self.rng
        if self.loss > 0.0:
            for _ in range(hops):
                if rng.random() < self.loss:
                    self.lost += 1
                    return
        delay = 0.0
        draw = self.exponential
        for _ in range(hops):
            delay += next(draw)
        self.call_at(self.now + delay * self.delay_mean, deliver, msg)

    def count(self, kind: int, hops: int) -> None:
        """Count ``hops`` messages of ``kind`` sent without an event each (a collapsed flood)."""
        cost = hops * self.hop_cost
        self.messages += cost
        self.by_kind[kind] = self.by_kind.get(kind, 0) + cost

    def run_until(self, stop: Callable[[], bool], max_time: float = float("inf")) -> None:
        """Run events in time order until ``stop()`` holds, the queue empties or ``max_time``."""
        heap = self._heap
        pop = heapq.heappop
        while heap and not stop():
            when, _, fn, args = pop(heap)
            if when > max_time:
                heapq.heappush(heap, (when, 0, fn, args))
                break
            self.now = when
            self.events += 1
            fn(*args)
