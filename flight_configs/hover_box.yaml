# A first flight: take off to 1.2 m, hover, fly a slow 0.5 m box (one 3 s window per side,
# stopping at every corner, peak speed about 0.3 m/s), hover, land. Tight limits and fence.
name: hover_box
vehicle:
  preset: px4_sih
  policy: px4_cascade
limits:
  max_speed_xy_m_s: 1.0
  max_speed_up_m_s: 1.0
  max_speed_down_m_s: 0.7
  max_accel_m_s2: 2.0
  max_tilt_deg: 15.0
  max_body_rate_deg_s: 90.0
  max_yaw_rate_deg_s: 45.0
link:
  url: udp://127.0.0.1:14643
trajectory:
  planner: min_jerk
  waypoints:                  # t s, x y z m (mission frame), yaw_deg
    - {t: 0.0,  x: 0.0, y: 0.0, z: 0.0, yaw_deg: 0.0}
    - {t: 3.0,  x: 0.5, y: 0.0, z: 0.0, yaw_deg: 0.0}
    - {t: 6.0,  x: 0.5, y: 0.5, z: 0.0, yaw_deg: 0.0}
    - {t: 9.0,  x: 0.0, y: 0.5, z: 0.0, yaw_deg: 0.0}
    - {t: 12.0, x: 0.0, y: 0.0, z: 0.0, yaw_deg: 0.0}
frame:
  origin: takeoff_point
  takeoff_height_m: 1.2
  heading: keep
geofence:
  shape: box
  x_min_m: -1.0
  x_max_m: 1.5
  y_min_m: -1.0
  y_max_m: 1.5
  min_altitude_m: 0.5
  max_altitude_m: 2.0
failsafe:
  offboard_loss_timeout_s: 1.0
  offboard_loss_action: land
  rc_loss_action: land
safety:
  abort_action: land
timing:
  prestream_s: 1.5
  hover_before_s: 3.0
  hover_after_s: 3.0
