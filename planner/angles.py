"""The planner's host-side angle wrap, for numpy code that must not import JAX (``planner.plan``,
evaluated at 100 Hz by the streamer). Traced code uses ``planner.geometry.wrap_angle``
(atan2 of sin and cos). No import here but ``math``.
"""

from __future__ import annotations

import math

__all__ = ["wrap_pi"]

_TWO_PI = 2.0 * math.pi


def wrap_pi(a):
    """Wrap an angle (rad; a float or a numpy array) to [-pi, pi), as ``groundstation.wire.wrap_pi``."""
    return (a + math.pi) % _TWO_PI - math.pi
