# The paper's set-up: a hummingbird-class quadrotor tracked by the SE(3) geometric controller,
# Lissajous waypoints (5 per 3 s window, N = 300 at dt = 0.01 s), amplitudes drawn from the
# paper's symmetric intervals [-0.65, 0.65] x [-0.55, 0.55] x [-0.55, 0.55] x [-0.6 pi, 0.6 pi]
# with a recorded seed. Planned dynamics-aware with the shipped SE(3) / hummingbird penalty (the
# window is solved offline from hover, then re-solved in flight from the measured odometry during
# the hover before it). One window: the shipped penalty was trained on starts near hover
# (|body rates| <= 0.5 rad/s), and after one of these figures (yaw swings up to 108 deg in 3 s)
# the vehicle enters the next window at 1-2 rad/s: a second window would be refused (exit 4).
name: lissajous_se3
vehicle:
  preset: hummingbird
  policy: se3
limits:                        # the paper's figures are brisk: yaw amplitudes up to 108 deg in 3 s
  max_speed_xy_m_s: 4.0
  max_speed_up_m_s: 2.5
  max_speed_down_m_s: 2.5
  max_accel_m_s2: 10.0
  max_tilt_deg: 45.0
  max_body_rate_deg_s: 400.0
  max_yaw_rate_deg_s: 500.0
link:
  url: udp://127.0.0.1:14641
  sim_link_dialect: auto
penalty:
  checkpoint: shipped          # planner/checkpoints/quadrotor_se3_hummingbird.*
  rho: 10.0
trajectory:
  planner: dynamics_aware
  window_steps: 300
  dt_s: 0.01
  lissajous:
    amplitudes: {x_m: 0.65, y_m: 0.55, z_m: 0.55, yaw_deg: 108.0}
    draw: uniform
    seed: 2                    # seeds 0, 1, 4 draw figures beyond PX4's MPC_Z_VEL_MAX_DN / MC_YAWRATE_MAX
    period_s: 3.0
    waypoints_per_period: 5
    windows: 1
frame:
  origin: takeoff_point
  takeoff_height_m: 1.5
  heading: keep
geofence:
  shape: cylinder
  max_radius_m: 3.0
  min_altitude_m: 0.5
  max_altitude_m: 3.0
timing:
  prestream_s: 1.5
  hover_before_s: 2.0
  hover_after_s: 2.0
