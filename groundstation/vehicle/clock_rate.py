"""How fast the vehicle's clock runs against the ground station's.

PX4 SITL with SIH is not lockstep: on a busy machine its simulated clock ran at 0.44-0.99 x real
time, while the ground station plays the plan on its own (monotonic) clock, so a slow vehicle is
asked to fly the reference faster than planned. The rate is measured from the vehicle's timestamps
(ODOMETRY.time_usec) against their receive times over a window of ``window_s`` ground seconds.

A receive time is the vehicle's send time plus a delay that is never negative: transport, and the
ground station's event loop, which on a busy host reads a backlog of datagrams in one burst a second
late. The ratio of the window's end points takes that delay at face value (a CI run that stalled at
the window's start read a vehicle at 0.70 x as 0.86 x). The estimate here is the one of Moon,
Skelly and Towsley ("Estimation and removal of clock skew from network delay measurements", 1999):
the line t_recv = a + t_vehicle / rate that lies below every sample and is closest to them on
average, which is the edge of the samples' lower convex hull above the mean vehicle time. Samples
delivered late lie above that line and do not move it; only the least-delayed ones do.
A reset of the vehicle's clock (it went backwards) restarts the window.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

#: how often (ground seconds) ``add`` refreshes ``min_rate``: the hull is O(samples in the window)
MIN_RATE_EVERY_S = 0.5


@dataclass(frozen=True)
class ClockRate:
    rate: float  # vehicle seconds per ground second over the window
    window_s: float  # ground seconds the figure spans


def skew_rate(samples: collections.abc.Sequence[tuple[float, float]]) -> float | None:
    """Vehicle seconds per ground second from (t_recv, t_vehicle) pairs in vehicle-time order: the
    inverse slope of the lower-hull edge over the mean vehicle time (Moon et al.'s linear program)."""
    hull: list[tuple[float, float]] = []  # (x = t_vehicle, y = t_recv), the lower hull
    for y, x in samples:
        while len(hull) >= 2:
            (ox, oy), (ax, ay) = hull[-2], hull[-1]
            if (ax - ox) * (y - oy) - (ay - oy) * (x - ox) > 0.0:
                break  # a left turn: hull[-1] stays on the lower hull
            hull.pop()
        hull.append((x, y))
    if len(hull) < 2:
        return None
    x_mean = sum(s[1] for s in samples) / len(samples)
    j = next(i for i in range(1, len(hull)) if hull[i][0] >= x_mean or i == len(hull) - 1)
    (x0, y0), (x1, y1) = hull[j - 1], hull[j]
    if x1 <= x0 or y1 <= y0:
        return None
    return (x1 - x0) / (y1 - y0)


class ClockRateMeter:
    """Feed (receive time, vehicle time) pairs in seconds; ``rate()`` once a window is full."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self._samples: collections.deque[tuple[float, float]] = collections.deque()
        self.min_rate: float | None = None  # slowest full-window rate seen (set by every rate())
        self._min_rate_at = -float("inf")

    def add(self, t_recv: float, t_vehicle: float) -> None:
        q = self._samples
        if q and t_vehicle <= q[-1][1]:
            if t_vehicle == q[-1][1]:
                return  # the same vehicle instant again (a duplicate): nothing new
            q.clear()  # the vehicle's clock went backwards (a reboot): start again
        q.append((t_recv, t_vehicle))
        while len(q) > 2 and q[-1][0] - q[1][0] >= self.window_s:
            q.popleft()
        if t_recv - self._min_rate_at >= MIN_RATE_EVERY_S:
            self._min_rate_at = t_recv
            self.rate()

    def rate(self) -> ClockRate | None:
        q = self._samples
        if len(q) < 2:
            return None
        dg = q[-1][0] - q[0][0]
        if dg < self.window_s:
            return None
        rate = skew_rate(q)
        if rate is None:
            return None
        if self.min_rate is None or rate < self.min_rate:
            self.min_rate = rate
        return ClockRate(rate, dg)
