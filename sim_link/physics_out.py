"""Layout of the flat read-out vector one physics control step returns (no JAX here, so that the
MAVLink side can read it without importing the physics)."""

P = slice(0, 3)  # true position, ENU, m
V = slice(3, 6)  # velocity, ENU, m/s
R = slice(6, 15)  # world-from-body rotation (ENU from FLU), row-major
C = 15  # actual mass-normalised collective thrust, m/s^2
W = slice(16, 19)  # actual body rates (FLU), rad/s
U = slice(19, 23)  # controller output u = (c_cmd, wx, wy, wz) (FLU), before latency
CONTACT = 23  # 1.0 when the vehicle touched the floor during the step
SIZE = 24
