"""The tracking cost g of the paper (eq. pi-tracking), for a fixed policy pi:

    g_{rho,pi}(x_0, r_{0:N}) = rho * E + U
    E = sum_{t=0}^{N}   |p_t - p_ref,t|^2 + wrap(psi_t - psi_ref,t)^2          (m^2, rad^2)
    U = sum_{t=0}^{N-1} (u_t - u_hover)^T D (u_t - u_hover)

Inputs are penalised as deviations from hover (raw thrust squared would be a large constant).
D = diag(1e-3, 1e-3, 1e-3, 1e-3) on (c [m/s^2], wx, wy, wz [rad/s]) by default. Measured at the
default rho = 10 on the paper's minimum-jerk Lissajous references (16 draws, seed 0) with the PX4
SIH vehicle (lag, saturation, drag on), rho E / g was 0.61-0.98 (mean 0.85) under SE(3) and
0.89-1.00 (mean 0.98) under the PX4 cascade, so g is a tracking penalty, not an effort penalty
(tests/test_rollout.py checks >= 0.5; bench/rollouts.py prints the figures). Caveat: on a vehicle
the SE(3) law tracks almost exactly (HUMMINGBIRD preset, 5 ms lags: millimetre errors), U, which
is then mostly the yaw-rate feed-forward the reference itself demands, can exceed rho E
(fractions 0.03-0.86 measured); choose a smaller D there if g must stay tracking-dominated.
E and U do not depend on rho.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from planner.geometry import wrap_angle

RHO_DEFAULT = 10.0


@dataclass(frozen=True)
class CostWeights:
    """D = diag(D) on (u - u_hover); rho is not here (g = rho E + U, see tracking_cost)."""

    D: tuple[float, ...] = (1e-3, 1e-3, 1e-3, 1e-3)

    def __post_init__(self):
        d = tuple(float(x) for x in self.D)
        if any(not x >= 0 for x in d):
            raise ValueError(f"D must be non-negative, got {self.D}")
        object.__setattr__(self, "D", d)


def tracking_error(p, psi, p_ref, psi_ref):
    """E = sum_t |p_t - p_ref,t|^2 + wrap(psi_t - psi_ref,t)^2.

    p, p_ref: (N+1, k, *batch); psi, psi_ref: (N+1, *batch): time first, then components
    (any trailing axes are a batch and are kept)."""
    e_p = jnp.sum((p - p_ref) ** 2, axis=(0, 1))
    e_psi = jnp.sum(wrap_angle(psi - psi_ref) ** 2, axis=0)
    return e_p + e_psi


def input_cost(us, u_hover, weights: CostWeights = CostWeights()):
    """U = sum_t (u_t - u_hover)^T D (u_t - u_hover); us: (N, m, *batch), u_hover: (m,)."""
    m = us.shape[1]
    if len(weights.D) != m:
        raise ValueError(f"D has {len(weights.D)} entries but inputs have {m}")
    extra = (1,) * (us.ndim - 2)
    D = jnp.asarray(weights.D, us.dtype).reshape((m,) + extra)
    du = us - jnp.asarray(u_hover, us.dtype).reshape((m,) + extra)
    return jnp.sum(D * du * du, axis=(0, 1))


def tracking_cost(E, U, rho=RHO_DEFAULT):
    """g = rho * E + U."""
    return rho * E + U
