"""The mission-level entry point of the planner: one function for every planning method.

Above both ``planner.dynamics_aware`` (one window r_{0:N}: its problem and solver) and
``planner.replan`` (the windows of a long mission solved in order, each splicing exactly onto the
previous reference), so neither of them needs the other lazily: a mission of one or more windows
goes ``plan_with`` -> ``plan_dynamics_aware`` -> ``replan.plan_mission`` -> ``dynamics_aware``.
Every method returns a ``planner.plan.Plan`` with segments ``mission[k]``.
"""

from __future__ import annotations

from planner import plan as planmod
from planner import replan
from planner.dynamics_aware import DynamicsAwareConfig, DynamicsAwareError
from planner.protocols import System, TrackingPolicy

__all__ = ["METHODS", "plan_dynamics_aware", "plan_with"]

#: The planning methods ``plan_with`` knows.
METHODS = ("min_jerk", "polynomial", "dynamics_aware")


def plan_dynamics_aware(
    windows,
    x0,
    config: DynamicsAwareConfig = DynamicsAwareConfig(),
    *,
    penalty=None,
    system: System | None = None,
    policy: TrackingPolicy | None = None,
) -> planmod.Plan:
    """The dynamics-aware Plan of one or more consecutive windows (planner.plan.window_list forms).

    One window: solved from the vehicle state x0, at rest at both ends. Several: solved in order
    by planner.replan (each window starts exactly where the previous reference ends, its end
    velocity and acceleration anchored to the minimum-jerk spline through all the waypoints), the
    penalty's x0 of window k > 0 predicted by a rollout of the planner's model (system, policy)
    along the previous window. Returns planner.plan.Plan with segments ``mission[k]``."""
    return replan.plan_mission(windows, x0, config, penalty=penalty, system=system, policy=policy)


def plan_with(
    method: str,
    windows,
    *,
    x0=None,
    config: DynamicsAwareConfig = DynamicsAwareConfig(),
    penalty=None,
    system: System | None = None,
    policy: TrackingPolicy | None = None,
) -> planmod.Plan:
    """One entry point for every planning method, each returning a planner.plan.Plan:
    ``min_jerk``, ``polynomial`` (the non-smooth baseline, evaluation only) and ``dynamics_aware``
    (``config.objective`` tracking | flown_path, ``config.penalty`` learned | exact)."""
    if method == "min_jerk":
        return planmod.plan_min_jerk(windows)
    if method == "polynomial":
        return planmod.plan_polynomial(windows)
    if method == "dynamics_aware":
        if x0 is None:
            raise DynamicsAwareError("dynamics_aware planning needs the vehicle state x0")
        return plan_dynamics_aware(windows, x0, config, penalty=penalty, system=system, policy=policy)
    raise DynamicsAwareError(f"unknown planning method {method!r}; choose one of {', '.join(METHODS)}")
