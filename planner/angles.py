"""Angle wrapping, the planner's one definition, for JAX and numpy alike.

Written with arithmetic operators only, so the same function serves the traced cost and rollout
(``planner.geometry`` re-exports it) and the host-side numpy code that must not import JAX
(``planner.plan``, evaluated at 100 Hz by the streamer). No import here but ``math``.
"""

from __future__ import annotations

import math

__all__ = ["wrap_angle"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Wrap an angle (rad; a float, numpy or JAX array) to [-pi, pi): a - 2 pi floor((a + pi) / 2 pi).

    Exact for |a| < pi (the floor is 0) and with gradient 1 everywhere (the floor's is 0), so
    a yaw error psi - psi_ref keeps its full precision and slope however small it is."""
    return a - _TWO_PI * ((a + math.pi) // _TWO_PI)
