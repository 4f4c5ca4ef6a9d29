"""The paper's tracking policy pi_q: the SE(3) geometric controller (Lee, Leok, McClamroch 2010),
as transcribed by RotorPy's SE3Control, with the collective-thrust-and-body-rates (ctbr) output of
the paper's input u = (c, w_cmd).

With e_p = p - p_ref, e_v = v - v_ref (all mass-normalised, so RotorPy's force gains kp m, kd m
become kp, kd):

    a_des = -kp e_p - kd e_v + a_ref + g e3            (F_des / m)
    c     = a_des . R e3                               (RotorPy's u1 / m)
    b3    = a_des / |a_des|,  b1c = (cos psi_ref, sin psi_ref, 0)
    b2    = b3 x b1c / |b3 x b1c|,  b1 = b2 x b3,  R_des = [b1 b2 b3]
    e_R   = vee(R_des^T R - R^T R_des) / 2
    w_cmd = R^T R_des w_ff - kR e_R

w_ff is the body-rate feed-forward of differential flatness (Mellinger and Kumar 2011) in the
desired frame, from the reference jerk and yaw rate, with the flat-output thrust |a_des|:

    h_w  = (j_ref - (b3 . j_ref) b3) / |a_des|
    w_ff = (-h_w . b2, h_w . b1, psi_dot_ref (e3 . b3))

R^T R_des carries w_ff from the desired body frame into the actual one (Lee's e_Omega = Omega -
R^T R_d Omega_d); on the reference R = R_des and it is the identity. The rate loop that turns
w_cmd into moments is below this abstraction: the vehicle model's body-rate lag stands in for it.
The policy does not saturate c; the vehicle does.

Layout: component-first (planner.geometry), so ``act`` runs on one sample (x.p (3,), r (14,)) or
on a batch in the trailing axes (x.p (3, B), r (14, B)).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp

from planner import geometry as geo
from planner import reference as ref
from planner.params import HUMMINGBIRD, QuadParams, SE3Gains
from planner.quadrotor import QuadState


class SE3Terms(NamedTuple):
    """Intermediate quantities of one SE(3) evaluation (for tests and diagnostics)."""

    a_des: jnp.ndarray  # F_des / m, (3,)
    c: jnp.ndarray  # commanded mass-normalised thrust, ()
    R_des: jnp.ndarray  # (3, 3)
    e_R: jnp.ndarray  # (3,)
    w_ff: jnp.ndarray  # (3,), desired body frame
    w_cmd: jnp.ndarray  # (3,), actual body frame


def se3_terms(params: QuadParams, gains: SE3Gains, x: QuadState, r) -> SE3Terms:
    """Evaluate the SE(3) law at state x for the 14-value reference r."""
    p = x.p
    # r is component-first like the state: r[POS] is p_ref (3, *batch).
    e_p = p - r[ref.POS]
    e_v = x.v - r[ref.VEL]
    a_des = geo.offset(r[ref.ACC] - geo.scale(e_p, gains.kp) - geo.scale(e_v, gains.kd), (0.0, 0.0, params.gravity))
    c = geo.dot(a_des, x.R[:, 2])
    a_norm = geo.norm(a_des)
    b3 = a_des / a_norm
    psi = r[ref.YAW]
    b1c = jnp.stack([jnp.cos(psi), jnp.sin(psi), jnp.zeros_like(psi)])
    b2 = geo.normalize(geo.cross(b3, b1c))
    b1 = geo.cross(b2, b3)
    R_des = jnp.stack([b1, b2, b3], axis=1)
    M = geo.matmul(geo.transpose(R_des), x.R)  # R_des^T R; R^T R_des is its transpose
    Mt = geo.transpose(M)
    e_R = 0.5 * geo.vee(M - Mt)
    j = r[ref.JERK]
    h_w = (j - geo.dot(b3, j) * b3) / a_norm
    w_ff = jnp.stack([-geo.dot(h_w, b2), geo.dot(h_w, b1), r[ref.YAW_RATE] * b3[2]])
    w_cmd = geo.matvec(Mt, w_ff) - geo.scale(e_R, gains.kR)
    return SE3Terms(a_des=a_des, c=c, R_des=R_des, e_R=e_R, w_ff=w_ff, w_cmd=w_cmd)


@dataclass(frozen=True)
class SE3Policy:
    """pi_q = SE(3) geometric controller; stateless (cstate = ()).

    Attributes: params (the vehicle: mass-normalised gravity), gains, dt (the controller-step
    period it assumes, s: the planner's 100 Hz).
    """

    component_first = True  # batches may sit in trailing axes (planner.rollout)

    params: QuadParams = HUMMINGBIRD
    gains: SE3Gains = field(default_factory=SE3Gains)
    dt: float = 0.01

    def init(self, x0: QuadState):
        return ()

    def act(self, cstate, x: QuadState, r):
        t = se3_terms(self.params, self.gains, x, r)
        return jnp.concatenate([t.c[None], t.w_cmd], axis=0), cstate
