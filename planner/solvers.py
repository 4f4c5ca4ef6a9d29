"""Smooth unconstrained / box-constrained minimisers for the planners, as pure jit-able functions.

Every solver here has the shape ``solve(fun, x0, config) -> SolverResult`` where ``fun`` maps a
pytree of arrays to a scalar and is traced once (call the solver inside ``jax.jit``; ``vmap`` over
the data ``fun`` closes over to solve a batch of problems at once).

- ``"lbfgs"``: optax's L-BFGS (``optax.lbfgs``: two-loop recursion, memory 10, zoom line search
  satisfying the strong Wolfe conditions) in a ``lax.while_loop``. The project's default: on the
  planner's problems it reaches the same objective as the paper's solver with fewer objective
  evaluations (bench/plan.py measures both).
- ``"lbfgsb"``: jaxopt's L-BFGS-B, the paper's solver ("At test time, we use the 'L-BFGS-B'
  solver from jaxopt"), kept as the reference. Without finite bounds it is plain L-BFGS with
  jaxopt's own line search.
- ``"pgd"``: jaxopt's ProjectedGradient (accelerated, backtracking), the solver of the paper's
  unicycle experiment ("we set the maximum number of iterations for projected gradient descent to
  50"); needs a ``projection``.

Stopping rule (all three): the Euclidean norm of the gradient (for PGD jaxopt's fixed-point
residual) below ``tol``, or ``maxiter`` iterations. The planners normalise their objective by its
value at the warm start, so ``tol`` is scale-free.

JAXopt is unmaintained and warns so at import; that one warning is filtered here, around the
import, and nowhere else.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
import optax.tree_utils as otu

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="JAXopt is no longer maintained", category=DeprecationWarning)
    import jaxopt

SOLVERS = ("lbfgs", "lbfgsb", "pgd")
LINESEARCHES = ("backtracking", "zoom")
DEFAULT_SOLVER = "lbfgs"


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Solver choice and stopping rule (hashable: a static argument of ``jit``).

    name: one of SOLVERS. maxiter: iteration cap (the paper's PGD: 50). tol: gradient-norm
    (PGD: fixed-point residual) threshold. memory: L-BFGS history length. stepsize: PGD's fixed
    step (0: backtracking line search, jaxopt's default).
    """

    name: str = DEFAULT_SOLVER
    maxiter: int = 100
    tol: float = 1e-4
    memory: int = 10
    stepsize: float = 0.0
    linesearch: str = "zoom"

    def __post_init__(self):
        if self.linesearch not in LINESEARCHES:
            raise ValueError(f"unknown line search {self.linesearch!r}; choose one of {', '.join(LINESEARCHES)}")
        if self.name not in SOLVERS:
            raise ValueError(f"unknown solver {self.name!r}; choose one of {', '.join(SOLVERS)}")
        if int(self.maxiter) < 1:
            raise ValueError(f"maxiter must be >= 1, got {self.maxiter}")
        if not float(self.tol) > 0:
            raise ValueError(f"tol must be > 0, got {self.tol}")
        if int(self.memory) < 1:
            raise ValueError(f"memory must be >= 1, got {self.memory}")
        if float(self.stepsize) < 0:
            raise ValueError(f"stepsize must be >= 0, got {self.stepsize}")


class SolverResult(NamedTuple):
    """x: the minimiser found; value: fun(x); iterations: iterations made; converged: the stopping
    rule was met before maxiter (and the value is finite); grad_norm: the final gradient norm
    (PGD: residual)."""

    x: Any
    value: jax.Array
    iterations: jax.Array
    converged: jax.Array
    grad_norm: jax.Array


def _lbfgs_optax(fun: Callable, x0, config: SolverConfig) -> SolverResult:
    if config.linesearch == "zoom":
        opt = optax.lbfgs(memory_size=config.memory)
    else:
        # Armijo backtracking that stores the gradient of the accepted point. Measured on the
        # exact SE(3) window (50 iterations): slower to compile and to run than zoom, and the
        # same objective; kept selectable.
        opt = optax.lbfgs(
            memory_size=config.memory,
            linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=20, store_grad=True),
        )
    value_and_grad = optax.value_and_grad_from_state(fun)

    def body(carry):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        return optax.apply_updates(x, updates), state

    def cond(carry):
        _, state = carry
        it = otu.tree_get(state, "count")
        g = otu.tree_get(state, "grad")
        v = otu.tree_get(state, "value")
        return (it == 0) | ((it < config.maxiter) & (otu.tree_norm(g) >= config.tol) & jnp.isfinite(v))

    x, state = jax.lax.while_loop(cond, body, (x0, opt.init(x0)))
    # The state carries value and grad at the last accepted point (== x).
    value = otu.tree_get(state, "value")
    gnorm = otu.tree_norm(otu.tree_get(state, "grad"))
    it = otu.tree_get(state, "count")
    return SolverResult(
        x=x, value=value, iterations=it, converged=(gnorm < config.tol) & jnp.isfinite(value), grad_norm=gnorm
    )


def _lbfgsb_jaxopt(fun: Callable, x0, config: SolverConfig, bounds=None) -> SolverResult:
    solver = jaxopt.LBFGSB(fun=fun, maxiter=config.maxiter, tol=config.tol, history_size=config.memory, unroll=False)
    if bounds is None:
        bounds = (
            jax.tree_util.tree_map(lambda a: jnp.full_like(a, -jnp.inf), x0),
            jax.tree_util.tree_map(lambda a: jnp.full_like(a, jnp.inf), x0),
        )
    x, state = solver.run(x0, bounds=bounds)
    return SolverResult(
        x=x,
        value=state.value,
        iterations=state.iter_num,
        converged=(state.error < config.tol) & jnp.isfinite(state.value),
        grad_norm=state.error,
    )


def _pgd_jaxopt(fun: Callable, x0, config: SolverConfig, projection: Callable, hyperparams_proj=None) -> SolverResult:
    solver = jaxopt.ProjectedGradient(
        fun=fun, projection=projection, maxiter=config.maxiter, tol=config.tol, stepsize=config.stepsize, unroll=False
    )
    x, state = solver.run(x0, hyperparams_proj=hyperparams_proj)
    value = fun(x)
    return SolverResult(
        x=x,
        value=value,
        iterations=state.iter_num,
        converged=(state.error < config.tol) & jnp.isfinite(value),
        grad_norm=state.error,
    )


def minimise(
    fun: Callable,
    x0,
    config: SolverConfig = SolverConfig(),
    *,
    bounds=None,
    projection: Callable | None = None,
    hyperparams_proj=None,
) -> SolverResult:
    """Minimise ``fun`` from ``x0`` with the solver named in ``config`` (see the module docstring).

    ``bounds`` (lower, upper pytrees) only for "lbfgsb"; ``projection(x, hyperparams_proj)`` is
    required by "pgd" and refused by the others (they are unconstrained: the planners put their
    equality constraints into the parametrisation instead).
    """
    if config.name == "pgd":
        if projection is None:
            raise ValueError("solver 'pgd' needs a projection")
        return _pgd_jaxopt(fun, x0, config, projection, hyperparams_proj)
    if projection is not None:
        raise ValueError(f"solver {config.name!r} is unconstrained; use 'pgd' for a projection")
    if config.name == "lbfgsb":
        return _lbfgsb_jaxopt(fun, x0, config, bounds)
    if bounds is not None:
        raise ValueError("bounds are only supported by solver 'lbfgsb'")
    return _lbfgs_optax(fun, x0, config)
