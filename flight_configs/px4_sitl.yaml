# PX4's own SITL (v1.16, built-in SIH quadrotor, `make px4_sitl sihsim_quadx`): instance 0's
# offboard link sends from UDP 14580 to 14540, so the ground station binds 127.0.0.1:14540;
# the autopilot is sysid 1, compid 1. PX4 ignores the private jerk message: dialect off.
name: px4_sitl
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
  max_yaw_rate_deg_s: 120.0
  # PX4 v1.16 SIH's yaw authority (px4-flights/full_flight): a reference of 92 deg/s and 225 deg/s^2
  # gave 26 deg/s RMS yaw rate error (22 deg RMS yaw error, unallocated yaw torque in 6-28 % of
  # samples); the yaw is the first thing PX4's allocation gives up. Yaw acceleration is the limit.
  max_yaw_accel_deg_s2: 100.0
link:
  url: udp://127.0.0.1:14540
  target_sysid: 1
  target_compid: 1
  sim_link_dialect: off
trajectory:
  planner: min_jerk
  lissajous:
    amplitudes: {x_m: 0.4, y_m: 0.4, z_m: 0.25, yaw_deg: 10.0}  # 30 deg asked 251 deg/s^2
    draw: fixed
    period_s: 3.0
    waypoints_per_period: 5
    windows: 2
frame:
  origin: takeoff_point
  takeoff_height_m: 2.0
  heading: keep
geofence:
  shape: cylinder
  max_radius_m: 4.0
  min_altitude_m: 0.5
  max_altitude_m: 4.0
failsafe:
  offboard_loss_timeout_s: 1.0
  offboard_loss_action: land
  rc_loss_action: land
timing:
  prestream_s: 1.5
  hover_before_s: 2.0
  hover_after_s: 2.0
