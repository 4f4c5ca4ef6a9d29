"""The ONE flattening order of the learned penalty's input mu = featurize(layout, x0, r_{0:N}).

The paper's augmented state is mu_0 = (x_0, r_{0:N}) (section 'Learning the tracking penalty');
the network phi(mu; theta) sees a fixed flattening of it. Training, inference and planning all go
through ``featurize`` with the layout stored in the checkpoint, so they cannot disagree (the
authors' released code flattened training and inference inputs in different orders).

Layouts (``FeatureLayout.kind``):

``"paper_raw"`` (quadrotor: 4 + 4 N values, 1,204 for N = 300; unicycle: 3 + 3 N): the authors'
    training layout. The actual initial (x, y, z, psi), then the reference rows r_1..r_N as
    (x, y, z, psi), interleaved step by step, in absolute world coordinates.

``"relative"`` (default; quadrotor: 10 + 14 (N / stride + 1) values, 864 for N = 300, stride 5):
    the closed loop of a quadrotor (model, SE(3) and PX4 cascade alike, isotropic in x-y, linear
    drag) is invariant under translations and under rotations about the world z axis, so the cost
    g(x_0, r) is too. The input is expressed in the frame F whose origin is the initial position p_0
    and whose x axis has the reference's initial heading psi_ref,0 (Rz = rot_z(psi_ref,0)):
        x0 block (10):  Rz^T v_0 (3); tilt (Rz^T R_0 e3)_x, _y (2); wrap(psi_0 - psi_ref,0) (1);
                        actual thrust c_0 (1) and body rates w_0 (3, body frame: invariant)
        rows n = 0, stride, 2 stride, ..., N, each 14 values:
                        Rz^T (p_ref - p_0) (3), Rz^T v_ref (3), Rz^T a_ref (3), Rz^T j_ref (3),
                        psi_ref - psi_ref,0 (1), psi_dot_ref (1)
    i.e. row-major (time slowest, channel fastest). The invariance holds exactly, so the network
    never has to learn it; the subsampled reference keeps the feed-forward channels the policies
    read and cuts the input (and the planner's gradient) by ``stride``.
    Unicycle ("relative"): x0 block (cos theta_0, sin theta_0), then every row (stride 1) of
    (x1 - x1_0, x2 - x2_0, theta_ref - theta_0, dx1, dx2, dtheta): 2 + 6 (N + 1) values.

Everything here is pure jnp, differentiable in ``ref`` and ``x0``, and vmap-able.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from planner import geometry as geo
from planner import reference as rf

SYSTEMS = ("quadrotor", "unicycle")
KINDS = ("relative", "paper_raw")
QUAD_X0_NAMES = ("v0_x", "v0_y", "v0_z", "tilt_x", "tilt_y", "yaw_offset", "c0", "w0_x", "w0_y", "w0_z")
QUAD_ROW_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az", "jx", "jy", "jz", "yaw", "yaw_rate")


class FeatureError(ValueError):
    """An input that does not fit the layout (wrong horizon, wrong reference width, ...)."""


@dataclass(frozen=True)
class FeatureLayout:
    """Which flattening of mu = (x_0, r_{0:N}) the network sees (see the module docstring).

    system: "quadrotor" (x0 a QuadState, ref (N+1, 14)) or "unicycle" (x0 (3,), ref (N+1, 6)).
    kind: "relative" or "paper_raw". N: horizon (ref has N+1 rows). stride: reference rows kept
    by "relative" (N must be a multiple of it; the unicycle uses 1).
    """

    system: str = "quadrotor"
    kind: str = "relative"
    N: int = 300
    stride: int = 5

    def __post_init__(self):
        if self.system not in SYSTEMS:
            raise FeatureError(f"layout system must be one of {SYSTEMS}, got {self.system!r}")
        if self.kind not in KINDS:
            raise FeatureError(f"layout kind must be one of {KINDS}, got {self.kind!r}")
        if int(self.N) < 1 or int(self.stride) < 1:
            raise FeatureError(f"layout N and stride must be >= 1, got N={self.N}, stride={self.stride}")
        object.__setattr__(self, "N", int(self.N))
        object.__setattr__(self, "stride", int(self.stride))
        if self.N % self.stride:
            raise FeatureError(f"layout N={self.N} must be a multiple of stride={self.stride}")

    @property
    def ref_width(self) -> int:
        return rf.DIM if self.system == "quadrotor" else 6

    @property
    def rows(self) -> tuple[int, ...]:
        """Reference row indices the layout reads."""
        if self.kind == "paper_raw":
            return tuple(range(1, self.N + 1))
        return tuple(range(0, self.N + 1, self.stride))

    @property
    def size(self) -> int:
        """Length of mu."""
        if self.kind == "paper_raw":
            k = 4 if self.system == "quadrotor" else 3
            return k + k * self.N
        if self.system == "quadrotor":
            return len(QUAD_X0_NAMES) + len(QUAD_ROW_NAMES) * len(self.rows)
        return 2 + 6 * len(self.rows)

    def names(self) -> tuple[str, ...]:
        """Human-readable name of every entry of mu (for reports and the domain check)."""
        if self.kind == "paper_raw":
            ch = ("x", "y", "z", "yaw") if self.system == "quadrotor" else ("x1", "x2", "theta")
            return tuple(f"x0_{c}" for c in ch) + tuple(f"r{n}_{c}" for n in self.rows for c in ch)
        if self.system == "quadrotor":
            return QUAD_X0_NAMES + tuple(f"r{n}_{c}" for n in self.rows for c in QUAD_ROW_NAMES)
        ch = ("x1", "x2", "theta", "dx1", "dx2", "dtheta")
        return ("cos_theta0", "sin_theta0") + tuple(f"r{n}_{c}" for n in self.rows for c in ch)


def check_ref(layout: FeatureLayout, ref) -> None:
    """Raise FeatureError unless ref has shape (layout.N + 1, width)."""
    shape = tuple(getattr(ref, "shape", ()))
    want = (layout.N + 1, layout.ref_width)
    if shape[-2:] != want:
        raise FeatureError(f"reference must have shape {want} for this penalty (N={layout.N}), got {shape}")


def _quad_frame(ref):
    """(Rz (3, 3), psi_ref,0) of the invariant frame F."""
    psi0 = ref[0, rf.YAW]
    return geo.rot_z(psi0), psi0


def featurize_quadrotor(layout: FeatureLayout, x0, ref):
    """mu for a quadrotor: x0 = QuadState (p, v, R, c, w), ref (N+1, 14)."""
    if layout.kind == "paper_raw":
        head = jnp.concatenate([x0.p, geo.yaw_of(x0.R)[None]])
        rows = ref[1:]
        body = jnp.concatenate([rows[:, rf.POS], rows[:, rf.YAW : rf.YAW + 1]], axis=-1)
        return jnp.concatenate([head, body.reshape(-1)])
    Rz, psi0 = _quad_frame(ref)
    RzT = Rz.T
    v0 = RzT @ x0.v
    b3 = RzT @ x0.R[:, 2]
    yaw_off = geo.wrap_angle(geo.yaw_of(x0.R) - psi0)
    head = jnp.concatenate([v0, b3[:2], yaw_off[None], jnp.reshape(x0.c, (1,)), x0.w])
    r = ref[:: layout.stride]

    def rot(block):
        return block @ Rz  # row-wise Rz^T b

    body = jnp.concatenate(
        [
            rot(r[:, rf.POS] - x0.p),
            rot(r[:, rf.VEL]),
            rot(r[:, rf.ACC]),
            rot(r[:, rf.JERK]),
            (r[:, rf.YAW] - psi0)[:, None],
            r[:, rf.YAW_RATE][:, None],
        ],
        axis=-1,
    )
    return jnp.concatenate([head, body.reshape(-1)])


def featurize_unicycle(layout: FeatureLayout, x0, ref):
    """mu for the unicycle: x0 (3,) = (x1, x2, theta), ref (N+1, 6) = (x1, x2, theta, dx1, dx2, dtheta)."""
    x0 = jnp.asarray(x0)
    if layout.kind == "paper_raw":
        return jnp.concatenate([x0, ref[1:, :3].reshape(-1)])
    r = ref[:: layout.stride]
    body = jnp.concatenate([r[:, :2] - x0[:2], (r[:, 2] - x0[2])[:, None], r[:, 3:6]], axis=-1)
    return jnp.concatenate([jnp.stack([jnp.cos(x0[2]), jnp.sin(x0[2])]), body.reshape(-1)])


def featurize(layout: FeatureLayout, x0, ref):
    """mu = featurize(layout, x0, r_{0:N}): the network input (layout.size,), see the module docstring."""
    check_ref(layout, ref)
    if layout.system == "quadrotor":
        return featurize_quadrotor(layout, x0, ref)
    return featurize_unicycle(layout, x0, ref)


def flown_indices(N: int, stride: int) -> tuple[int, ...]:
    """Time steps at which the flown path is recorded and predicted: 0, stride, ..., N."""
    if N % stride:
        raise FeatureError(f"flown-path stride {stride} must divide N={N}")
    return tuple(range(0, N + 1, stride))
