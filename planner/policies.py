"""The quadrotor's tracking policies pi by name: the one place a name becomes a controller.

``make_policy("px4_cascade" | "se3", params, px4=..., dt=...)`` builds the PX4 v1.16 cascade
(``planner.px4_cascade``: position P, velocity PID, attitude P, PX4's parameters) or the SE(3)
geometric controller (``planner.se3``) for the vehicle ``params`` (planner.params.QuadParams). The
dataset, the training, the mission planner and sim_link's onboard controller all build theirs
here, so a checkpoint learned for a (policy, vehicle, dt) is queried with the same controller the
vehicle flies. Importing this module is cheap; the controllers (JAX) are imported on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from planner.params import PX4CascadeParams, QuadParams
    from planner.protocols import TrackingPolicy

__all__ = ["QUADROTOR_POLICIES", "PolicyNameError", "make_policy"]

#: The quadrotor's tracking policies, by the names missions, datasets and checkpoints use.
QUADROTOR_POLICIES: tuple[str, ...] = ("px4_cascade", "se3")


class PolicyNameError(ValueError):
    """A policy name that is not one of QUADROTOR_POLICIES."""


def make_policy(
    name: str, params: QuadParams, *, px4: PX4CascadeParams | None = None, dt: float = 0.01
) -> TrackingPolicy:
    """The tracking policy pi called ``name`` for the vehicle ``params``, run every ``dt`` s.

    ``px4``: the PX4 cascade's parameters (default: PX4 v1.16's defaults, ``PX4CascadeParams()``);
    the SE(3) controller has none and does not read it. Only the vehicle's gravity enters either
    controller; its limits act in the vehicle model."""
    if name == "px4_cascade":
        from planner.params import PX4CascadeParams
        from planner.px4_cascade import PX4CascadePolicy

        return PX4CascadePolicy(params=params, px4=PX4CascadeParams() if px4 is None else px4, dt=dt)
    if name == "se3":
        from planner.se3 import SE3Policy

        return SE3Policy(params=params, dt=dt)
    raise PolicyNameError(f"unknown policy {name!r} (choose from {', '.join(QUADROTOR_POLICIES)})")
