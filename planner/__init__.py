"""planner: dynamics-aware reference planning for a quadrotor under a tracking policy, in JAX.

The paper's problem: choose a piecewise-polynomial reference r_{0:N}(c) through waypoints w that
minimises  sum_tau |r_tau - w_tau|^2 + g(x_0, r_{0:N}) + lambda S(c),  where g_{rho,pi} = rho E + U
is the closed-loop tracking cost of the vehicle f under its policy pi, and g_hat a network learned
from rollouts. The names a user needs are re-exported here:

- models and parameters: ``QuadParams`` and the presets, ``Quadrotor`` (f), ``QuadState``,
  ``Unicycle``; the protocols ``System``, ``TrackingPolicy``, ``Solver``;
- policies pi: ``make_policy(name, params, px4=..., dt=...)``, ``SE3Policy``,
  ``PX4CascadePolicy``, ``UnicyclePolicy``;
- references: ``Waypoints``, ``PiecewisePoly``, ``min_jerk``, ``wrap_angle``;
- rollout and cost: ``rollout_batch``, ``rollout_cost``, ``Rollout``, ``CostWeights``,
  ``RHO_DEFAULT`` (one closed loop: ``planner.rollout.rollout``);
- the learned penalty g_hat: ``LearnedPenalty``, ``PenaltyMeta``, ``PenaltyMismatch``;
- dynamics-aware planning: ``DynamicsAwareConfig``, ``solve_window``, ``Replanner``,
  ``plan_with``, ``plan_dynamics_aware``; the result, a ``Plan`` of ``PlanSegment``s, checked by
  ``feasibility.check`` against ``VehicleLimits``.

``import planner`` is cheap: each name is imported from its module on first use (PEP 562), so
code that needs only ``planner.params`` or ``planner.plan`` (numpy) never loads JAX.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> the module that defines it. No name here may be a submodule's (``rollout``,
#: ``cost``, ``plan``): ``from planner import rollout`` must keep meaning the module.
_EXPORTS: dict[str, str] = {
    # models and parameters
    "GRAVITY": "planner.params",
    "QuadParams": "planner.params",
    "SE3Gains": "planner.params",
    "PX4CascadeParams": "planner.params",
    "PRESETS": "planner.params",
    "HUMMINGBIRD": "planner.params",
    "CRAZYFLIE": "planner.params",
    "PX4_SIH": "planner.params",
    "Quadrotor": "planner.quadrotor",
    "QuadState": "planner.quadrotor",
    "hover_state": "planner.quadrotor",
    "Unicycle": "planner.unicycle",
    "System": "planner.protocols",
    "TrackingPolicy": "planner.protocols",
    "Solver": "planner.protocols",
    # policies
    "QUADROTOR_POLICIES": "planner.policies",
    "make_policy": "planner.policies",
    "SE3Policy": "planner.se3",
    "PX4CascadePolicy": "planner.px4_cascade",
    "UnicyclePolicy": "planner.unicycle",
    # references and polynomials
    "Waypoints": "planner.polynomials",
    "PiecewisePoly": "planner.polynomials",
    "min_jerk": "planner.polynomials",
    "wrap_angle": "planner.geometry",
    # rollout and cost
    "Rollout": "planner.rollout",
    "rollout_batch": "planner.rollout",
    "rollout_cost": "planner.rollout",
    "CostWeights": "planner.cost",
    "RHO_DEFAULT": "planner.cost",
    "tracking_cost": "planner.cost",
    # the learned penalty
    "LearnedPenalty": "planner.penalty",
    "PenaltyMeta": "planner.penalty",
    "PenaltyMismatch": "planner.penalty",
    # solvers
    "SolverConfig": "planner.solvers",
    "minimise": "planner.solvers",
    # dynamics-aware planning
    "DynamicsAwareConfig": "planner.dynamics_aware",
    "DynamicsAwareError": "planner.dynamics_aware",
    "Boundary": "planner.dynamics_aware",
    "solve_window": "planner.dynamics_aware",
    "Replanner": "planner.replan",
    "WindowPlanError": "planner.replan",
    "METHODS": "planner.mission",
    "plan_with": "planner.mission",
    "plan_dynamics_aware": "planner.mission",
    # the plan and its feasibility
    "Plan": "planner.plan",
    "PlanSegment": "planner.plan",
    "PlanDiagnostics": "planner.plan",
    "PlanError": "planner.plan",
    "plan_min_jerk": "planner.plan",
    "VehicleLimits": "planner.feasibility",
    "Geofence": "planner.feasibility",
    "FeasibilityReport": "planner.feasibility",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import a public name from its module on first use (and keep it: later lookups are plain)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'planner' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
