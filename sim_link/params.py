"""The vehicle's parameters, as PX4 keeps and serves them (MAVLink parameter protocol).

The table holds sim_link's own parameters (failsafe, take-off and landing behaviour), every
field of ``planner.params.PX4CascadeParams`` (the onboard controller's gains and limits) and the
identity/failsafe parameters a ground station reads at preflight, with PX4 v1.16's types and
default values (copied from the real SITL's list, px4-capture/main/param_list.json). Integers are
INT32 (type 6, sent bytewise), floats REAL32 (type 9); indices follow PX4's alphabetical order
over this subset. ``_HASH_CHECK`` (UINT32, index 65535) is a CRC32 over names and values.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from dataclasses import dataclass

from groundstation import wire
from planner.params import PX4CascadeParams

INT, FLOAT = wire.MAV_PARAM_TYPE_INT32, wire.MAV_PARAM_TYPE_REAL32
HASH_CHECK = "_HASH_CHECK"

DIALECT_PARAM = "GS_DIALECT"

# (name, type, PX4 v1.16 default). Order does not matter: the index is the sorted position.
_TABLE: tuple[tuple[str, int, float], ...] = (
    # Failsafes and arming (commander)
    ("COM_OF_LOSS_T", FLOAT, 1.0),
    ("COM_OBL_RC_ACT", INT, 0),
    ("NAV_RCL_ACT", INT, 2),
    ("COM_RCL_EXCEPT", INT, 0),
    ("COM_RC_IN_MODE", INT, 1),
    ("NAV_DLL_ACT", INT, 0),
    ("COM_DL_LOSS_T", INT, 10),
    ("COM_DLL_EXCEPT", INT, 0),
    ("COM_FAIL_ACT_T", FLOAT, 5.0),
    ("COM_DISARM_LAND", FLOAT, 2.0),
    ("COM_DISARM_PRFLT", FLOAT, 10.0),
    ("COM_SPOOLUP_TIME", FLOAT, 1.0),
    ("COM_ARM_WO_GPS", INT, 1),
    ("COM_POSCTL_NAVL", INT, 0),
    ("COM_RC_LOSS_T", FLOAT, 0.5),
    ("COM_OBC_LOSS_T", FLOAT, 5.0),
    # Mission / take-off / landing / RTL
    ("MIS_TAKEOFF_ALT", FLOAT, 2.5),
    ("MPC_TKO_RAMP_T", FLOAT, 3.0),
    ("MPC_TKO_SPEED", FLOAT, 1.5),
    ("MPC_LAND_SPEED", FLOAT, 0.7),
    ("MPC_LAND_ALT1", FLOAT, 10.0),
    ("MPC_LAND_ALT2", FLOAT, 5.0),
    ("MPC_LAND_CRWL", FLOAT, 0.3),
    ("MPC_XY_CRUISE", FLOAT, 5.0),
    ("RTL_RETURN_ALT", FLOAT, 30.0),
    ("RTL_DESCEND_ALT", FLOAT, 10.0),
    ("RTL_LAND_DELAY", FLOAT, 0.0),
    ("LNDMC_TRIG_TIME", FLOAT, 1.0),
    ("LNDMC_Z_VEL_MAX", FLOAT, 0.25),
    ("LNDMC_XY_VEL_MAX", FLOAT, 1.5),
    # Identity and link
    ("MAV_SYS_ID", INT, 1),
    ("MAV_COMP_ID", INT, 1),
    ("MAV_FWDEXTSP", INT, 1),
    ("MAV_PROTO_VER", INT, 2),
    ("SYS_AUTOSTART", INT, 10040),
    ("SYS_VEHICLE_RESP", FLOAT, -0.4),
    ("IMU_INTEG_RATE", INT, 250),
    ("IMU_GYRO_RATEMAX", INT, 800),
    ("EKF2_PREDICT_US", INT, 10000),
    # Position control parameters PX4 has but the cascade emulation does not read
    ("MPC_XY_VEL_ALL", FLOAT, -10.0),
    ("MPC_Z_VEL_ALL", FLOAT, -3.0),
    ("MPC_USE_HTE", INT, 1),
    ("MPC_TILTMAX_LND", FLOAT, 12.0),
    ("MPC_ACC_HOR_MAX", FLOAT, 5.0),
    ("MPC_ACC_HOR", FLOAT, 3.0),
    ("MPC_ACC_UP_MAX", FLOAT, 4.0),
    ("MPC_ACC_DOWN_MAX", FLOAT, 3.0),
    ("MPC_JERK_MAX", FLOAT, 8.0),
    ("MPC_JERK_AUTO", FLOAT, 4.0),
    ("MPC_ACC_DECOUPLE", INT, 1),
    ("MPC_VEL_LP", FLOAT, 0.0),
    ("MPC_VEL_NF_FRQ", FLOAT, 0.0),
    ("MPC_YAWRAUTO_MAX", FLOAT, 45.0),
    ("MC_ROLLRATE_P", FLOAT, 0.15),
    ("MC_ROLLRATE_I", FLOAT, 0.2),
    ("MC_ROLLRATE_D", FLOAT, 0.003),
    ("MC_PITCHRATE_P", FLOAT, 0.15),
    ("MC_PITCHRATE_I", FLOAT, 0.2),
    ("MC_PITCHRATE_D", FLOAT, 0.003),
    ("MC_YAWRATE_P", FLOAT, 0.2),
    ("MC_YAWRATE_I", FLOAT, 0.1),
    ("MC_YAWRATE_D", FLOAT, 0.0),
    ("MC_RR_INT_LIM", FLOAT, 0.3),
    ("MC_AT_EN", INT, 1),
    # Not PX4's: tells a ground station that this vehicle understands the project's private
    # dialect (GS_SETPOINT_JERK). PX4 has no such parameter and does not answer a read of it.
    (DIALECT_PARAM, INT, 1),
)
READ_ONLY = frozenset({DIALECT_PARAM})

# The onboard controller's parameters: every PX4CascadeParams field, REAL32 as in PX4.
CONTROLLER_NAMES: tuple[str, ...] = PX4CascadeParams.names()
_DEFAULT_CASCADE = PX4CascadeParams()


class ParamStoreError(ValueError):
    """A parameter name or value the vehicle does not accept."""


@dataclass(frozen=True)
class ParamInfo:
    name: str
    param_type: int
    index: int


def _build_table() -> dict[str, tuple[int, float]]:
    out = {n: (t, v) for n, t, v in _TABLE}
    for n in CONTROLLER_NAMES:
        out[n] = (FLOAT, float(getattr(_DEFAULT_CASCADE, n)))
    return out


class ParamStore:
    """Values, types and indices of the vehicle's parameters; PX4's wire encoding via wire."""

    def __init__(self, overrides: dict[str, float] | None = None, sysid: int = 1, compid: int = 1):
        table = _build_table()
        self._names = sorted(table)
        self._info = {n: ParamInfo(n, table[n][0], i) for i, n in enumerate(self._names)}
        self._values: dict[str, float | int] = {}
        for n in self._names:
            t, v = table[n]
            self._values[n] = int(v) if t == INT else float(v)
        self._values["MAV_SYS_ID"], self._values["MAV_COMP_ID"] = int(sysid), int(compid)
        for n, v in (overrides or {}).items():
            self.set(n, v)

    # ----------------------------------------------------------------------------- access
    @property
    def count(self) -> int:
        return len(self._names)

    def names(self) -> list[str]:
        return list(self._names)

    def has(self, name: str) -> bool:
        return name in self._info

    def info(self, name: str) -> ParamInfo:
        try:
            return self._info[name]
        except KeyError:
            raise ParamStoreError(f"unknown parameter {name!r}") from None

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def get(self, name: str) -> float | int:
        self.info(name)
        return self._values[name]

    def __getitem__(self, name: str) -> float | int:
        return self.get(name)

    def set(self, name: str, value) -> float | int:
        """Set a value (typed as the parameter); returns the stored value. ParamStoreError if invalid."""
        info = self.info(name)
        if name in READ_ONLY:
            raise ParamStoreError(f"parameter {name} is read-only")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParamStoreError(f"parameter {name} needs a number, got {value!r}") from None
        if v != v:
            raise ParamStoreError(f"parameter {name} cannot be NaN")
        if info.param_type == INT:
            if v != int(v):
                raise ParamStoreError(f"parameter {name} is an integer, got {value!r}")
            v = int(v)
        else:
            v = float(struct.unpack("<f", struct.pack("<f", v))[0])  # stored as REAL32, as PX4
        if name in CONTROLLER_NAMES:
            try:  # the controller's own validation (ranges, orderings)
                dataclasses.replace(self.cascade(), **{name: float(v)})
            except ValueError as e:
                raise ParamStoreError(f"parameter {name} = {v}: {e}") from None
        self._values[name] = v
        return v

    def set_from_wire(self, name: str, param_value: float) -> float | int:
        """PARAM_SET: decode the float field with the parameter's own type (PX4: bytewise ints)."""
        info = self.info(name)
        return self.set(name, wire.decode_param_value(param_value, info.param_type))

    def wire_value(self, name: str) -> tuple[float, int, int]:
        """(param_value float field, param_type, param_index) as PX4 sends them."""
        info = self.info(name)
        return wire.encode_param_value(self._values[name], info.param_type), info.param_type, info.index

    def hash_check(self) -> int:
        """CRC32 over (name, value bytes) of every parameter: changes when any value changes."""
        crc = 0
        for n in self._names:
            val, _, _ = self.wire_value(n)
            crc = zlib.crc32(n.encode() + struct.pack("<f", val), crc)
        return crc & 0xFFFFFFFF

    def hash_wire_value(self) -> float:
        return wire.encode_param_value(self.hash_check(), wire.MAV_PARAM_TYPE_UINT32)

    def cascade(self) -> PX4CascadeParams:
        """The onboard controller's parameters as they are now."""
        return PX4CascadeParams.from_mapping({n: self._values[n] for n in CONTROLLER_NAMES})
