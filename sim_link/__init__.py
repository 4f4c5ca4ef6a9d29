"""sim_link: a software-in-the-loop vehicle that speaks MAVLink as PX4 v1.16 does.

Its physics and onboard controller are the planner's own quadrotor model and tracking policy
(planner.quadrotor, planner.px4_cascade / planner.se3); its MAVLink side (modes, arming, offboard,
failsafes, telemetry, parameters) follows px4-facts.md and the PX4 SITL capture.

    python -m sim_link --port 0 [--remote HOST:PORT] [--stats-file PATH] ...   (see --help)

    from sim_link.server import SimVehicle
    async with SimVehicle(SimConfig(port=0)) as v: ...

Nothing heavy is imported here (JAX only in sim_link.physics).
"""
