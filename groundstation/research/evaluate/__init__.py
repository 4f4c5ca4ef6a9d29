"""``groundstation evaluate``: the paper's evaluation, with the true closed-loop cost.

Quadrotor, for each policy (``se3`` = SE(3) on the hummingbird, ``px4_cascade`` = the PX4 cascade on
the PX4 SIH vehicle, results labelled ``se3`` and ``px4``): held-out Lissajous waypoint sets drawn
exactly as in training (planner.lissajous, symmetric amplitude intervals, 5 waypoints over 3 s) from
a recorded seed that is not the checkpoint's training or test seed; for every rho, the planners

    min_jerk, polynomial (the non-smooth baseline), dynamics_aware (learned penalty, hard
    waypoints), exact_bound (the same problem with the exact rollout cost), and beyond the paper
    flown_path (learned flown-path head) and flown_path_exact

are scored by closed-loop rollouts of the planner's own model (never by the network):
g_true = rho E + U, its parts E and U, J = waypoint error of the reference + g_true, and the RMS
waypoint distance of the reference (at the waypoint times) and of the flown path. Then the
long-horizon replanning experiment (windows of 300 steps spliced by planner.replan), and the
unicycle experiment (relative tracking cost over rho; solve times of learned-penalty PGD vs iLQR).

Writes ``results/quadrotor.json`` (the means), ``results/evaluation_full.json`` (every experiment's
record without the example paths), ``results/README.md`` (regenerated every run, with the seeds) and
the figures in ``results/figures/``.

One module per experiment, each importing only this package's constants and
groundstation.research.scoring:

    quadrotor  the planners on held-out sets (evaluate_policy, summary)
    replan     the long-horizon replanning experiment (replan_experiment)
    unicycle   the unicycle experiment (unicycle_problem, unicycle_experiment)
    report     the figures and results/README.md (figures, targets, readme, strip)
    command    the command line (add_evaluate_arguments, run_evaluate, main)
"""

DEFAULT_RHOS = (1.0, 3.0, 10.0, 30.0, 100.0)
DEFAULT_RHO = 10.0
DEFAULT_SEED = 20261213
PLANNERS = ("min_jerk", "polynomial", "dynamics_aware", "exact_bound")
EXTRA_PLANNERS = ("flown_path", "flown_path_exact")
