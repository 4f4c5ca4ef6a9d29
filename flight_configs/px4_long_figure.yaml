# long_figure.yaml flown on PX4 v1.16 SITL (SIH quadrotor; README: Flying against PX4 SITL): the same
# figure and planner, PX4's offboard link (instance 0 sends from UDP 14580 to 14540; autopilot 1/1;
# PX4 ignores the private jerk message: dialect off) and PX4's yaw authority as a limit.
#
# A long figure that needs replanning: four 3 s windows of the Lissajous figure (12 s of mission),
# PX4-class vehicle and policy, planned dynamics-aware with the shipped PX4-cascade / PX4_SIH
# penalty. Every window is solved offline before take-off (x_0 of window k+1 predicted along
# window k); in flight each window is re-solved from the measured odometry shortly before it is
# flown and spliced if it is in time, feasible and continuous (groundstation.flight.live_plan).
# The windows meet without stopping (planner.replan, end: anchored), so the vehicle enters
# window k+1 still moving; those entry states must stay inside the penalty's training domain
# (shipped PX4 penalty: |v0| <= 3.1 m/s, tilt <= 27 deg, |w0| <= 1.5 rad/s at a splice): with a
# 100 deg yaw swing the plan is refused (exit 4, rate_offset), and the planned references must
# pass the limits below (the trust radius stored with the checkpoint is the largest that keeps
# validation plans as flyable as minimum jerk: groundstation trust).
name: px4_long_figure
vehicle:
  preset: px4_sih
  policy: px4_cascade
limits:
  max_speed_xy_m_s: 3.0
  max_speed_up_m_s: 1.5
  max_speed_down_m_s: 1.0
  max_accel_m_s2: 6.0
  max_tilt_deg: 35.0
  max_body_rate_deg_s: 180.0
  max_yaw_rate_deg_s: 150.0     # PX4's MC_YAWRATE_MAX is 200
  max_yaw_accel_deg_s2: 100.0   # SIH's yaw authority: see px4_sitl.yaml
link:
  url: udp://127.0.0.1:14540
  target_sysid: 1
  target_compid: 1
  sim_link_dialect: off
penalty:
  checkpoint: shipped          # planner/checkpoints/quadrotor_px4_cascade_px4_sih.*
  rho: 10.0
trajectory:
  planner: dynamics_aware
  lissajous:
    amplitudes: {x_m: 0.35, y_m: 0.3, z_m: 0.2, yaw_deg: 10.0}
    draw: uniform
    seed: 7
    period_s: 3.0
    waypoints_per_period: 5
    windows: 4
frame:
  origin: takeoff_point
  takeoff_height_m: 1.5
  heading: keep
geofence:
  shape: cylinder
  max_radius_m: 3.5
  min_altitude_m: 0.5
  max_altitude_m: 3.0
failsafe:
  offboard_loss_timeout_s: 1.0
  offboard_loss_action: land
  rc_loss_action: land
timing:
  prestream_s: 1.5
  hover_before_s: 2.0
  hover_after_s: 2.0
