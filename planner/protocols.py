"""The shapes the planner's pieces have, as ``typing.Protocol``s (structural: nothing subclasses them).

Three roles meet in every closed-loop computation of the paper's cost g_{rho,pi}(x_0, r_{0:N}) =
rho E + U:

- :class:`TrackingPolicy` pi: the onboard controller u_t = pi(x_t, r_t) with its own state
  (``planner.se3.SE3Policy``, ``planner.px4_cascade.PX4CascadePolicy``,
  ``planner.unicycle.UnicyclePolicy``);
- :class:`System` f: the vehicle model x_{t+1} = f(x_t, u_t) and the read-outs the tracking error
  E compares with the reference (``planner.quadrotor.Quadrotor``, ``planner.unicycle.Unicycle``);
- :class:`Solver`: an unconstrained (or box / projected) minimiser of a scalar JAX function
  (``planner.solvers.minimise``).

Implementations are frozen dataclasses (hashable: static arguments of ``jax.jit``) whose methods are
pure JAX functions. ``planner.rollout`` checks the system and policy methods at run time; these
protocols say the same thing to a reader and a type checker. The way optax states its
``GradientTransformation`` (a pair ``init``, ``update``) is the model: a policy is a pair
``init``, ``act``. Nothing here imports JAX.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    from planner.solvers import SolverConfig, SolverResult

__all__ = ["TrackingPolicy", "System", "Solver"]

#: A JAX pytree (the state x, a controller state, solver iterates): Any to a type checker.
PyTree = Any
#: A JAX array (the input u, a reference row r_t, ...).
Array = Any


@runtime_checkable
class TrackingPolicy(Protocol):
    """pi: a tracking controller run once per control period dt.

    ``init(x0) -> cstate`` gives the controller's own state (any pytree, ``()`` if stateless);
    ``act(cstate, x_t, r_t) -> (u_t, cstate)`` the input from the state and the reference row
    r_t (planner.reference layout for the quadrotor), held for ``dt`` seconds."""

    #: The controller period it assumes, s (a Python float: static under jit).
    dt: float

    def init(self, x0: PyTree) -> PyTree: ...

    def act(self, cstate: PyTree, x: PyTree, r_t: Array) -> tuple[Array, PyTree]: ...


@runtime_checkable
class System(Protocol):
    """f: the model the closed loop runs (``planner.rollout``) and what E and U read from it.

    ``step(x, u, dt)``: one control period with the input held (ZOH). ``position`` / ``yaw`` of a
    state and ``ref_position`` / ``ref_yaw`` of a reference row enter E = sum_t |p_t - p_ref,t|^2
    + wrap(psi_t - psi_ref,t)^2; ``u_hover(dtype)`` is the input U measures deviations from."""

    def step(self, x: PyTree, u: Array, dt: float) -> PyTree: ...

    def position(self, x: PyTree) -> Array: ...

    def yaw(self, x: PyTree) -> Array: ...

    def ref_position(self, r: Array) -> Array: ...

    def ref_yaw(self, r: Array) -> Array: ...

    def u_hover(self, dtype: Any = ...) -> Array: ...


class Solver(Protocol):
    """A minimiser of ``fun(x) -> scalar`` from ``x0`` (``planner.solvers.minimise``).

    ``bounds`` (lower, upper) for a box-constrained solver, ``projection(x, hyperparams_proj)``
    for projected gradient descent; the planners keep their equality constraints in the
    parametrisation c = c_p + Z xi, so they call it unconstrained."""

    def __call__(
        self,
        fun: Callable[[PyTree], Array],
        x0: PyTree,
        config: SolverConfig = ...,
        *,
        bounds: tuple[PyTree, PyTree] | None = None,
        projection: Callable | None = None,
        hyperparams_proj: Any = None,
    ) -> SolverResult: ...
