"""Typed views of the MAVLink messages the ground station reads and writes.

pymavlink generates its dialect modules at install time and ships no type information,
so to a type checker every decoded message is ``Any``. These protocols say what the
ground station relies on: :class:`MavMessage` is any decoded or built message (pymavlink's
``MAVLink_message``), and one protocol per message type names the fields read, with the
units and frames of the MAVLink common set (``common.xml``). A handler annotated with one
of them has its field accesses checked (``msg.relative_alt`` where ``relative_alt`` is not
declared is an error), and the link, registry, telemetry and forwarder pass
:class:`MavMessage` instead of ``Any``.

Nothing is checked at run time: pymavlink's classes satisfy these structurally, and the
link narrows by ``get_type()`` before it hands a message to a typed handler.
"""

from __future__ import annotations

from typing import Any, Protocol

__all__ = [
    "AdsbVehicle",
    "Attitude",
    "CommandAck",
    "CommandLong",
    "EstimatorFlags",
    "ExtendedSysState",
    "GlobalPositionInt",
    "Heartbeat",
    "HomePosition",
    "MavMessage",
    "ParamValue",
    "SetMode",
    "StatusText",
    "SysStatus",
]


class MavMessage(Protocol):
    """Any MAVLink message, as pymavlink decodes it or builds it for sending."""

    def get_type(self) -> str: ...

    def get_msgId(self) -> int: ...

    def get_srcSystem(self) -> int: ...

    def get_srcComponent(self) -> int: ...

    def get_msgbuf(self) -> bytes | bytearray: ...

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes: ...


class Heartbeat(MavMessage, Protocol):
    """HEARTBEAT (0): ``type`` MAV_TYPE, ``autopilot`` MAV_AUTOPILOT, ``base_mode``
    MAV_MODE_FLAG bits, ``custom_mode`` the autopilot's own mode number, ``system_status``
    MAV_STATE."""

    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int


class GlobalPositionInt(MavMessage, Protocol):
    """GLOBAL_POSITION_INT (33): WGS84 ``lat``/``lon`` in 1e-7 deg, ``alt`` above MSL
    and ``relative_alt`` above home in mm, NED ground speed ``vx``/``vy``/``vz`` in cm/s,
    ``hdg`` in cdeg (UINT16_MAX unknown), ``time_boot_ms`` the vehicle's clock."""

    time_boot_ms: int
    lat: int
    lon: int
    alt: int
    relative_alt: int
    vx: int
    vy: int
    vz: int
    hdg: int


class Attitude(MavMessage, Protocol):
    """ATTITUDE (30): FRD body to NED Euler angles in rad, body rates in rad/s."""

    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


class CommandAck(MavMessage, Protocol):
    """COMMAND_ACK (77): the MAV_CMD ``command`` answered with a MAV_RESULT ``result``."""

    command: int
    result: int


class CommandLong(MavMessage, Protocol):
    """COMMAND_LONG (76) and the fields COMMAND_INT (75) shares with it: a MAV_CMD with
    up to seven float parameters for ``target_system``/``target_component``."""

    target_system: int
    target_component: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float


class SetMode(MavMessage, Protocol):
    """SET_MODE (11, deprecated for MAV_CMD_DO_SET_MODE, still what many GCSs send)."""

    target_system: int
    base_mode: int
    custom_mode: int


class ParamValue(MavMessage, Protocol):
    """PARAM_VALUE (22): ``param_id`` (up to 16 chars, NUL padded; pymavlink gives str or
    bytes), the value as a float whatever ``param_type`` (MAV_PARAM_TYPE) says."""

    param_id: str | bytes
    param_value: float
    param_type: int
    param_count: int
    param_index: int


class ExtendedSysState(MavMessage, Protocol):
    """EXTENDED_SYS_STATE (245): ``landed_state`` MAV_LANDED_STATE."""

    vtol_state: int
    landed_state: int


class EstimatorFlags(MavMessage, Protocol):
    """EKF_STATUS_REPORT (193, ArduPilot: EKF_STATUS_FLAGS bits) and ESTIMATOR_STATUS (230,
    PX4: ESTIMATOR_STATUS_FLAGS bits): the estimator's ``flags``. The two enums share the
    bit positions the start-up checks (attitude, velocity, absolute horizontal position)."""

    flags: int


class SysStatus(MavMessage, Protocol):
    """SYS_STATUS (1): MAV_SYS_STATUS_SENSOR bits present, enabled and healthy."""

    onboard_control_sensors_present: int
    onboard_control_sensors_enabled: int
    onboard_control_sensors_health: int


class HomePosition(MavMessage, Protocol):
    """HOME_POSITION (242): WGS84 ``latitude``/``longitude`` 1e-7 deg, ``altitude`` MSL mm."""

    latitude: int
    longitude: int
    altitude: int


class StatusText(MavMessage, Protocol):
    """STATUSTEXT (253): ``severity`` MAV_SEVERITY and up to 50 chars of ``text``."""

    severity: int
    text: str


class AdsbVehicle(MavMessage, Protocol):
    """ADSB_VEHICLE (246): a transponder's report. ``lat``/``lon`` 1e-7 deg, ``altitude``
    mm (MSL or geometric, per ``altitude_type``), ``heading`` cdeg, ``hor_velocity`` and
    ``ver_velocity`` cm/s (vertical positive up), ``tslc`` s since last communication,
    ``flags`` ADSB_FLAGS validity bits."""

    ICAO_address: int
    lat: int
    lon: int
    altitude_type: int
    altitude: int
    heading: int
    hor_velocity: int
    ver_velocity: int
    callsign: str
    emitter_type: int
    tslc: int
    flags: int
    squawk: int
