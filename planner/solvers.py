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

Progress rule ("lbfgs" and "lbfgsb", off unless ``progress_window`` > 0): also stop at iteration
k >= P = ``progress_window`` when the objective fell by at most ``progress_rtol`` of its value over
the last P iterations, f_{k-P} - f_k <= progress_rtol |f_k|. On the PX4-cascade window the
gradient rule alone runs into the 100-iteration cap on nearly every window (19 of 20) while the
objective has nearly stopped moving. Measured (bench/plan.py's 20 held-out windows, 200-iteration
histories of the objective): P = 10 and rtol = 5e-3 stop at 47 iterations (median), 0.46 % (mean) above the
objective at 100; rtol = 1e-3 at 59, 0.15 % above. The true closed-loop g is less forgiving than
the learned objective: in ``groundstation evaluate`` (PX4 cascade, 50 held-out sets, rho 1, 3, 10,
30, 100, paired against the gradient rule and the cap alone, same code) rtol = 5e-3 raised the mean
g by +3.2, +3.8, +1.6, +4.2, +2.5 %, rtol = 1e-3 by +1.8, +1.1, -0.6, +1.6, +1.1 % (paired 95 %
intervals +-2.2, 1.8, 1.3, 1.4, 1.0 %: worse than the cap at rho 30 and 100) in 57-62 iterations
instead of 93. rtol = 3e-4 (the same sets, planned and scored by evaluate's own
``scoring.plan_and_score``): +0.04, -0.20, -0.92, +0.16, -0.53 % (+-0.84, 1.64, 1.41, 1.37, 1.06 %)
in 70-77 iterations instead of 93-94: the same g as the cap at every rho; SE(3) at rho 10: the
same g (-0.00 %) in 20.1 iterations instead of 21.9. ``PLANNING_SOLVER`` (P = 10, rtol = 3e-4) is
what a mission's windows are solved with; bench/plan.py measures its PX4 window against the cap
alone in the same run.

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
    step (0: backtracking line search, jaxopt's default). progress_window, progress_rtol: the
    progress rule of the module docstring (both 0: off; PGD has no objective in its state and
    refuses it).
    """

    name: str = DEFAULT_SOLVER
    maxiter: int = 100
    tol: float = 1e-4
    memory: int = 10
    stepsize: float = 0.0
    linesearch: str = "zoom"
    progress_window: int = 0
    progress_rtol: float = 0.0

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
        if int(self.progress_window) < 0 or not float(self.progress_rtol) >= 0:
            raise ValueError(
                f"progress_window and progress_rtol must be >= 0, got {self.progress_window}, {self.progress_rtol}"
            )
        if (int(self.progress_window) > 0) != (float(self.progress_rtol) > 0):
            raise ValueError(
                "progress_window and progress_rtol go together (both > 0: the progress rule; both 0: off), "
                f"got {self.progress_window}, {self.progress_rtol}"
            )
        if self.progress and self.name == "pgd":
            raise ValueError("solver 'pgd' has no progress rule (its state carries no objective value)")

    @property
    def progress(self) -> bool:
        """The progress rule is on."""
        return int(self.progress_window) > 0


#: what a mission's windows are solved with: L-BFGS, at most 100 iterations, gradient rule and the
#: progress rule (P = 10, rtol = 3e-4; measured in the module docstring)
PLANNING_SOLVER = SolverConfig(progress_window=10, progress_rtol=3e-4)


class SolverResult(NamedTuple):
    """x: the minimiser found; value: fun(x); iterations: iterations made; converged: a stopping
    rule (gradient or progress) was met before maxiter (and the value is finite); grad_norm: the
    final gradient norm (PGD: residual); stalled: the progress rule stopped it (False when off)."""

    x: Any
    value: jax.Array
    iterations: jax.Array
    converged: jax.Array
    grad_norm: jax.Array
    stalled: Any = False


def _history(config: SolverConfig, f0):
    """The progress rule's ring of the last P + 1 objective values, f_0 in slot 0 (a length-1
    placeholder when the rule is off)."""
    n = int(config.progress_window) + 1 if config.progress else 1
    return jnp.full((n,), jnp.inf, jnp.result_type(f0)).at[0].set(f0)


def _record(config: SolverConfig, hist, k, f):
    """The ring with f_k in its slot."""
    return hist.at[k % hist.shape[0]].set(f) if config.progress else hist


def _stalled(config: SolverConfig, hist, k, f):
    """f_{k-P} - f_k <= rtol |f_k| at k >= P (False when the rule is off)."""
    if not config.progress:
        return jnp.zeros((), bool)
    P = int(config.progress_window)
    old = hist[(k - P) % hist.shape[0]]
    return (k >= P) & (old - f <= float(config.progress_rtol) * jnp.abs(f))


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
        x, state, hist = carry
        value, grad = value_and_grad(x, state=state)
        hist = _record(config, hist, otu.tree_get(state, "count"), value)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        x = optax.apply_updates(x, updates)
        return x, state, _record(config, hist, otu.tree_get(state, "count"), otu.tree_get(state, "value"))

    def cond(carry):
        _, state, hist = carry
        it = otu.tree_get(state, "count")
        g = otu.tree_get(state, "grad")
        v = otu.tree_get(state, "value")
        going = (it < config.maxiter) & (otu.tree_norm(g) >= config.tol) & jnp.isfinite(v)
        return (it == 0) | (going & ~_stalled(config, hist, it, v))

    state0 = opt.init(x0)
    x, state, hist = jax.lax.while_loop(cond, body, (x0, state0, _history(config, otu.tree_get(state0, "value"))))
    # The state carries value and grad at the last accepted point (== x).
    value = otu.tree_get(state, "value")
    gnorm = otu.tree_norm(otu.tree_get(state, "grad"))
    it = otu.tree_get(state, "count")
    stalled = _stalled(config, hist, it, value) & (gnorm >= config.tol)
    return SolverResult(
        x=x,
        value=value,
        iterations=it,
        converged=((gnorm < config.tol) | stalled) & jnp.isfinite(value),
        grad_norm=gnorm,
        stalled=stalled,
    )


def _lbfgsb_jaxopt(fun: Callable, x0, config: SolverConfig, bounds=None) -> SolverResult:
    solver = jaxopt.LBFGSB(fun=fun, maxiter=config.maxiter, tol=config.tol, history_size=config.memory, unroll=False)
    if bounds is None:
        bounds = (
            jax.tree_util.tree_map(lambda a: jnp.full_like(a, -jnp.inf), x0),
            jax.tree_util.tree_map(lambda a: jnp.full_like(a, jnp.inf), x0),
        )
    if not config.progress:
        x, state = solver.run(x0, bounds=bounds)
        stalled = jnp.zeros((), bool)
    else:
        # jaxopt's own loop (IterativeSolver._run: one update unrolled, then while error > tol
        # and fewer than maxiter), with the progress rule in its condition
        state = solver.init_state(x0, bounds=bounds)
        hist = _history(config, state.value)
        x, state = solver.update(x0, state, bounds=bounds)
        hist = _record(config, hist, state.iter_num, state.value)

        def cond(carry):
            _, st, h = carry
            going = (st.iter_num < config.maxiter) & (st.error > config.tol)
            return going & ~_stalled(config, h, st.iter_num, st.value)

        def body(carry):
            x, st, h = carry
            x, st = solver.update(x, st, bounds=bounds)
            return x, st, _record(config, h, st.iter_num, st.value)

        x, state, hist = jax.lax.while_loop(cond, body, (x, state, hist))
        stalled = _stalled(config, hist, state.iter_num, state.value) & (state.error >= config.tol)
    return SolverResult(
        x=x,
        value=state.value,
        iterations=state.iter_num,
        converged=((state.error < config.tol) | stalled) & jnp.isfinite(state.value),
        grad_norm=state.error,
        stalled=stalled,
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
