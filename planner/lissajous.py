"""The paper's Lissajous waypoint sets (quadrotor section, eq. lissajous).

    x_n = A_x (1 - cos(2 pi n / T)),  y_n = A_y sin(2 pi n / T),
    z_n = A_z sin(2 pi n / T),        psi_n = A_psi sin(2 pi n / T),

with period T = 3 s and 5 equally spaced waypoints including both ends (t = 0, 0.75, ..., 3 s).
Every curve starts and ends at the offset with zero yaw, so windows chain into long multi-period
figures for replanning. Amplitudes are drawn uniformly from the symmetric intervals the paper
states (the authors' released code drew one-sided amplitudes and used 7 waypoints; we follow the
paper). Positions are ENU metres relative to ``offset``; yaw is the ENU heading in rad.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from planner.polynomials import Waypoints

PERIOD = 3.0  # T [s]
N_WAYPOINTS = 5
# Half-widths of the symmetric amplitude intervals (A_x, A_y, A_z, A_psi).
AMPLITUDE_BOUNDS = (0.65, 0.55, 0.55, 0.6 * math.pi)


@functools.partial(jax.jit, static_argnames=("T", "n_waypoints"))
def lissajous_waypoints(
    amplitudes, T: float = PERIOD, n_waypoints: int = N_WAYPOINTS, t0: float = 0.0, offset=(0.0, 0.0, 0.0)
) -> Waypoints:
    """Waypoints of one Lissajous period for amplitudes (A_x, A_y, A_z, A_psi).

    Times t0 + linspace(0, T, n_waypoints); the phase 2 pi (t - t0) / T restarts at t0.
    jitted (T and n_waypoints static) and vmap-able over ``amplitudes`` (shape (4,)).
    """
    if n_waypoints < 2:
        raise ValueError(f"n_waypoints must be >= 2 (both ends), got {n_waypoints}")
    if not T > 0:
        raise ValueError(f"period T must be positive, got {T}")
    a = jnp.asarray(amplitudes, dtype=float)
    if a.shape != (4,):
        raise ValueError(f"amplitudes must be (A_x, A_y, A_z, A_psi), got shape {a.shape}")
    tau = jnp.linspace(0.0, T, n_waypoints)
    phase = 2.0 * jnp.pi * tau / T
    s, c = jnp.sin(phase), jnp.cos(phase)
    p = jnp.stack([a[0] * (1.0 - c), a[1] * s, a[2] * s], axis=-1) + jnp.asarray(offset, float)
    return Waypoints(t=t0 + tau, p=p, yaw=a[3] * s)


@functools.partial(jax.jit, static_argnames=("n",))
def sample_amplitudes(key: jax.Array, n: int) -> jax.Array:
    """(n, 4) amplitudes drawn uniformly from [-b, b] for b in AMPLITUDE_BOUNDS."""
    b = jnp.asarray(AMPLITUDE_BOUNDS)
    return jax.random.uniform(key, (n, 4), minval=-b, maxval=b)


@functools.partial(jax.jit, static_argnames=("n", "T", "n_waypoints"))
def sample_waypoints(
    key: jax.Array, n: int, T: float = PERIOD, n_waypoints: int = N_WAYPOINTS, t0: float = 0.0, offset=(0.0, 0.0, 0.0)
) -> Waypoints:
    """A batch of n random Lissajous waypoint sets: Waypoints with t (n, W+1), p (n, W+1, 3),
    yaw (n, W+1). The draw is determined by ``key`` (record its seed)."""
    amps = sample_amplitudes(key, n)
    return jax.vmap(lambda a: lissajous_waypoints(a, T, n_waypoints, t0, offset))(amps)


@functools.partial(jax.jit, static_argnames=("T", "n_waypoints"))
def lissajous_windows(
    amplitudes, T: float = PERIOD, n_waypoints: int = N_WAYPOINTS, t0: float = 0.0, offset=(0.0, 0.0, 0.0)
) -> Waypoints:
    """Consecutive windows for replanning: ``amplitudes`` (K, 4), one Lissajous period per row.

    Window k covers [t0 + k T, t0 + (k + 1) T]; returns a batch Waypoints with leading axis K.
    Each window starts and ends at ``offset`` with zero yaw, so consecutive windows meet
    (with one row repeated, the figure repeats every T)."""
    amps = jnp.asarray(amplitudes, dtype=float)
    if amps.ndim != 2 or amps.shape[1] != 4:
        raise ValueError(f"amplitudes must have shape (K, 4), got {amps.shape}")
    starts = t0 + T * jnp.arange(amps.shape[0])
    return jax.vmap(lambda a, s: lissajous_waypoints(a, T, n_waypoints, s, offset))(amps, starts)


def concatenate_windows(windows: Waypoints) -> Waypoints:
    """Join a batch of K consecutive windows (from ``lissajous_windows``) into one long Waypoints
    with K (W) + 1 points; the shared boundary points are kept once. Host-side (it checks that
    the windows are consecutive on concrete values), not for use under jit."""
    t, p, yaw = windows.t, windows.p, windows.yaw
    if t.ndim != 2:
        raise ValueError(f"expected a batch of windows with t of shape (K, W+1), got {t.shape}")
    if not (jnp.allclose(t[1:, 0], t[:-1, -1], atol=1e-6) and jnp.allclose(p[1:, 0], p[:-1, -1], atol=1e-5)):
        raise ValueError("windows are not consecutive: each must start where the previous ends")
    return Waypoints(
        t=jnp.concatenate([t[:, :-1].reshape(-1), t[-1:, -1]]),
        p=jnp.concatenate([p[:, :-1].reshape(-1, 3), p[-1:, -1]]),
        yaw=jnp.concatenate([yaw[:, :-1].reshape(-1), yaw[-1:, -1]]),
    )
