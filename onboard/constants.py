"""The robot's and the bus protocol's facts, defined once.

Robot (paper Table 1): the bar length b of SBv2 and the cables' rest-length range in units of b.
Bus (``docs/bus.md``): identifiers, rates, module count, status bits, heartbeat states, e-stop
sources and the hold sentinel; the DBC (``onboard/bus/superball.dbc``) is generated from them
(``onboard.bus.dbc_gen``). Everything else imports them from here.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

# --- the robot -----------------------------------------------------------------------------
BAR_LENGTH_M = 1.94  # b of SBv2 (paper Table 1)
REST_MIN_B = 0.25  # a cable's rest length, units of b: the actuators' range (paper Table 1)
REST_MAX_B = 0.75
# The spool motors' top speed: the Fast system's actuation rate, 30 cm/s (paper Table 1, the
# fastest SBv2's cables are specified to move), on the hardware's 8.9 mm effective spool radius
# (the nominal spool model, onboard.spool): 0.30 / 0.0089 = 33.7 rad/s.
MOTOR_MAX_VELOCITY_RAD_S = 34.0

# --- the bus -------------------------------------------------------------------------------
N_MODULES = 24  # one per cable; module id = cable id (docs/numbering.md)
CMD_GROUP = 3  # modules per motor command frame (three int16, then E2E counter and CRC)
N_MOTOR_FRAMES = N_MODULES // CMD_GROUP

ID_ESTOP = 0x010
ID_HEARTBEAT = 0x020
ID_MOTOR_CMD = 0x080  # + group 0..7
ID_STATE = 0x100  # + module
ID_ACCEL = 0x140  # + module
ID_GYRO = 0x180  # + module

RATE_HZ = {"STATE": 50, "ACCEL": 25, "GYRO": 25, "MOTOR_CMD": 50, "HEARTBEAT": 10, "ESTOP": 10}
PID_PERIOD_S = 1.0 / RATE_HZ["MOTOR_CMD"]  # the modules' STATE and the service's commands: 20 ms

HOLD_RAW = -0x8000  # a MOTOR_CMD slot's raw int16 that means hold (motor off, brake on)
VELOCITY_SCALE = 0.01  # rad/s per raw unit in MOTOR_CMD and STATE
HOLD_VELOCITY = HOLD_RAW * VELOCITY_SCALE  # -327.68: what a decoder without the value table shows

ONBOARD_SOURCE = 1  # the onboard service's ESTOP source id; other nodes use other ids


class Status(IntFlag):
    """STATE's status byte, one bit each (bit 7 reserved)."""

    MOTOR_ENABLED = 1 << 0
    FAULT_OVERCURRENT = 1 << 1
    FAULT_ENCODER = 1 << 2
    FAULT_IMU = 1 << 3
    ESTOP_LATCHED = 1 << 4
    HEARTBEAT_LOST = 1 << 5
    COMMAND_REJECTED = 1 << 6  # a commanding frame failed its E2E check since the last STATE


FAULT_BITS = Status.FAULT_OVERCURRENT | Status.FAULT_ENCODER | Status.FAULT_IMU


class HeartbeatState(IntEnum):
    """HEARTBEAT's state byte."""

    INIT = 0
    RUN = 1
    HOLD = 2
    ESTOP = 3
