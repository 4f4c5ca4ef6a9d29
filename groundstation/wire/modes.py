"""PX4's identity on the wire: custom modes (src/modules/commander/px4_custom_mode.h), base mode
flags, system status, landed state, command results, command ids and setpoint type-mask bits."""

from __future__ import annotations

import enum

MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


class MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class PX4Mode(enum.Enum):
    """PX4 flight modes by (main, sub), with their HEARTBEAT custom_mode value."""

    MANUAL = (MainMode.MANUAL, 0)
    ALTCTL = (MainMode.ALTCTL, 0)
    POSCTL = (MainMode.POSCTL, 0)
    ACRO = (MainMode.ACRO, 0)
    OFFBOARD = (MainMode.OFFBOARD, 0)
    STABILIZED = (MainMode.STABILIZED, 0)
    AUTO_TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    AUTO_LOITER = (MainMode.AUTO, AutoSubMode.LOITER)
    AUTO_MISSION = (MainMode.AUTO, AutoSubMode.MISSION)
    AUTO_RTL = (MainMode.AUTO, AutoSubMode.RTL)
    AUTO_LAND = (MainMode.AUTO, AutoSubMode.LAND)

    @property
    def main(self) -> int:
        return int(self.value[0])

    @property
    def sub(self) -> int:
        return int(self.value[1])

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.main, self.sub)

    @property
    def label(self) -> str:
        """PX4's spelling, e.g. ``AUTO.LOITER``."""
        return self.name.replace("_", ".", 1) if self.name.startswith("AUTO_") else self.name

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> PX4Mode | None:
        main, sub = decode_custom_mode(custom_mode)
        for mode in cls:
            if mode.main == main and (mode.sub == sub or (main != MainMode.AUTO and sub == 0)):
                return mode
        return None

    @classmethod
    def from_label(cls, label: str) -> PX4Mode:
        for mode in cls:
            if mode.label == label or mode.name == label:
                return mode
        raise ValueError(f"unknown PX4 mode {label!r}")


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """custom_mode = main_mode << 16 | sub_mode << 24 (PX4's union of two bytes at offsets 2, 3)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def mode_label(custom_mode: int) -> str:
    mode = PX4Mode.from_custom_mode(custom_mode)
    if mode is None:
        main, sub = decode_custom_mode(custom_mode)
        return f"UNKNOWN({main}.{sub})"
    return mode.label


# Observed base_mode values (px4-capture): AUTO.LOITER disarmed 29 (0x1d), armed 157 (0x9d);
# OFFBOARD armed 145 (0x91), disarmed 17 (0x11); POSCTL armed 209 (0xd1); AUTO.LAND armed 157.
_BASE_MODE_FLAGS = {
    MainMode.MANUAL: 0x40 | 0x01,  # manual input enabled + custom
    MainMode.STABILIZED: 0x40 | 0x10 | 0x01,
    MainMode.ACRO: 0x40 | 0x01,
    MainMode.ALTCTL: 0x40 | 0x10 | 0x01,
    MainMode.POSCTL: 0x40 | 0x10 | 0x01,  # 0x51 (0xd1 armed), as captured
    MainMode.AUTO: 0x10 | 0x08 | 0x04 | 0x01,  # 0x1d (0x9d armed), as captured
    MainMode.OFFBOARD: 0x10 | 0x01,  # 0x11 (0x91 armed), as captured
}


def base_mode_for(custom_mode: int, armed: bool) -> int:
    """HEARTBEAT base_mode as PX4 sends it: CUSTOM_MODE_ENABLED, the mode's flags, ARMED."""
    main, _ = decode_custom_mode(custom_mode)
    flags = _BASE_MODE_FLAGS.get(main, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    return flags | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


class SystemStatus(enum.IntEnum):
    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    POWEROFF = 7


class LandedState(enum.IntEnum):
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Result(enum.IntEnum):
    """MAV_RESULT of COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6


# MAV_CMD ids used by the project.
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
ARM_FORCE_MAGIC = 21196

# SET_POSITION_TARGET_LOCAL_NED type_mask bits: a set bit IGNORES the field.
TM_X, TM_Y, TM_Z = 1, 2, 4
TM_VX, TM_VY, TM_VZ = 8, 16, 32
TM_AX, TM_AY, TM_AZ = 64, 128, 256
TM_FORCE = 512
TM_YAW = 1024
TM_YAW_RATE = 2048
TM_POS = TM_X | TM_Y | TM_Z
TM_VEL = TM_VX | TM_VY | TM_VZ
TM_ACC = TM_AX | TM_AY | TM_AZ
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_ENU = 4
MAV_FRAME_BODY_NED = 8
