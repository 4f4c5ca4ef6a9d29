# The rehearsal default (`make run`): the paper's Lissajous figure flown by a PX4-class vehicle
# (PX4's SIH quadrotor model tracked by an emulation of PX4's OFFBOARD cascade), two 3 s
# replanning windows, whole flight about 25 s, planned dynamics-aware with the shipped PX4 penalty
# (inside its training domain: `groundstation plan` says so per window). `groundstation rehearse`
# flies it against sim_link; the report puts the flown cost beside the model's rollout of minimum
# jerk from the same start (the counterfactual), so that every run shows what the method buys.
name: default
vehicle:
  preset: px4_sih
  policy: px4_cascade
limits:                        # well inside PX4's defaults (MPC_XY_VEL_MAX 12, MPC_TILTMAX_AIR 45)
  max_speed_xy_m_s: 3.0
  max_speed_up_m_s: 1.5
  max_speed_down_m_s: 1.0
  max_accel_m_s2: 6.0
  max_tilt_deg: 35.0
  max_body_rate_deg_s: 180.0
  max_yaw_rate_deg_s: 120.0
link:
  # `groundstation rehearse` replaces the url with the ephemeral port of the sim_link it starts;
  # this one (not PX4's default 14540) is for a sim_link started by hand to send here.
  url: udp://127.0.0.1:14640
  target_sysid: 1
  target_compid: 1
  sim_link_dialect: auto
penalty:
  checkpoint: shipped          # planner/checkpoints/quadrotor_px4_cascade_px4_sih.*
  rho: 10.0
trajectory:
  planner: dynamics_aware       # min_jerk: the baseline, no penalty
  window_steps: 300
  dt_s: 0.01
  lissajous:                   # paper eq. (lissajous): 5 waypoints per 3 s period
    amplitudes: {x_m: 0.4, y_m: 0.4, z_m: 0.25, yaw_deg: 30.0}
    draw: fixed
    period_s: 3.0
    waypoints_per_period: 5
    windows: 2
frame:
  origin: takeoff_point
  takeoff_height_m: 1.5
  heading: keep
geofence:
  shape: cylinder
  max_radius_m: 3.0
  min_altitude_m: 0.5
  max_altitude_m: 3.0
failsafe:
  offboard_loss_timeout_s: 1.0 # COM_OF_LOSS_T
  offboard_loss_action: land   # COM_OBL_RC_ACT 4
  rc_loss_action: land         # NAV_RCL_ACT 3
stream:
  rate_hz: 100
safety:
  heartbeat_timeout_s: 3.0
  odometry_max_age_s: 0.3
  abort_action: land
logging:
  root: logs
  rerun: true
  mcap: true
timing:
  prestream_s: 1.5
  hover_before_s: 2.0
  hover_after_s: 2.0
