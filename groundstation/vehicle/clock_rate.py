"""How fast the vehicle's clock runs against the ground station's.

PX4 SITL with SIH is not lockstep: on a busy machine its simulated clock ran at 0.44-0.99 x real
time, while the ground station plays the plan on its own (monotonic) clock, so a slow vehicle is
asked to fly the reference faster than planned. The rate is measured from the vehicle's timestamps
(ODOMETRY.time_usec) against their receive times: over a window of ``window_s`` seconds,
rate = (vehicle time advanced) / (ground time advanced). Transport jitter of a few milliseconds
moves it by well under 1 % over 5 s; a reset of the vehicle's clock (it went backwards) restarts
the window.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockRate:
    rate: float  # vehicle seconds per ground second over the window
    window_s: float  # ground seconds the figure spans


class ClockRateMeter:
    """Feed (receive time, vehicle time) pairs in seconds; ``rate()`` once a window is full."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self._samples: collections.deque[tuple[float, float]] = collections.deque()
        self.min_rate: float | None = None  # slowest full-window rate seen

    def add(self, t_recv: float, t_vehicle: float) -> None:
        q = self._samples
        if q and t_vehicle < q[-1][1]:
            q.clear()  # the vehicle's clock went backwards (a reboot): start again
        q.append((t_recv, t_vehicle))
        while len(q) > 2 and q[-1][0] - q[1][0] >= self.window_s:
            q.popleft()
        r = self.rate()
        if r is not None and (self.min_rate is None or r.rate < self.min_rate):
            self.min_rate = r.rate

    def rate(self) -> ClockRate | None:
        q = self._samples
        if len(q) < 2:
            return None
        dg = q[-1][0] - q[0][0]
        if dg < self.window_s:
            return None
        return ClockRate((q[-1][1] - q[0][1]) / dg, dg)
