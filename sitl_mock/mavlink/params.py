"""A vehicle's parameters and the MAVLink parameter protocol's value encoding.

Only the parameters the mock's behaviour depends on, or a ground station reads, exist
(hover thrust, thrust curve, tilt limit, offboard / guided setpoint-loss timeouts, the
system id, ArduPilot's stream rates); a set of an unknown name is ignored, as
both autopilots do, and a rejected value is answered with the unchanged one so a GCS
sees the set did not take.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from sitl_mock.mavlink.dialect import mavlink

__all__ = ["INT16", "INT32", "REAL32", "ParamSpec", "ParamStore"]

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT32 = mavlink.MAV_PARAM_TYPE_INT32
_INTEGER_TYPES = frozenset({INT8, INT16, INT32})


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    min_value: float
    max_value: float
    param_type: int = REAL32
    read_only: bool = False

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name {self.name!r} is longer than MAVLink's 16 characters")


class ParamStore:
    """Ordered parameters of one vehicle.

    ``bytewise_ints`` selects PX4's encoding of integer parameters (the int32's bytes
    carried in the float field, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot
    sends every value as a float cast (``bytewise_ints=False``).
    """

    def __init__(self, specs: list[ParamSpec], *, bytewise_ints: bool) -> None:
        self._specs = {s.name: s for s in specs}
        self._order = [s.name for s in specs]
        self._values = {s.name: float(s.default) for s in specs}
        self.bytewise_ints = bytewise_ints

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def get(self, name: str) -> float:
        return self._values[name]

    def index_of(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str | None:
        return self._order[index] if 0 <= index < len(self._order) else None

    def names(self) -> list[str]:
        return list(self._order)

    def decode_wire(self, name: str, wire_value: float, wire_type: int) -> float | None:
        """The value a PARAM_SET carries, or None when it cannot be read."""
        spec = self._specs[name]
        if (
            spec.param_type == INT32
            and self.bytewise_ints
            and wire_type in (INT32, mavlink.MAV_PARAM_TYPE_UINT32)
        ):
            return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
        if not math.isfinite(wire_value):
            return None
        return float(wire_value)

    def encode_wire(self, name: str) -> tuple[float, int]:
        """``(param_value, param_type)`` of a PARAM_VALUE for ``name``."""
        spec = self._specs[name]
        value = self._values[name]
        if spec.param_type == INT32 and self.bytewise_ints:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0], INT32
        return value, spec.param_type

    def put(self, name: str, value: float) -> None:
        """Set ``name`` from the vehicle itself (read-only ones too, e.g. a stream rate
        a REQUEST_DATA_STREAM changed)."""
        self._values[name] = float(value)

    def set(self, name: str, value: float) -> bool:
        """Set ``name`` if the value is finite and inside its range; True when it took."""
        spec = self._specs.get(name)
        if spec is None or spec.read_only or not math.isfinite(value):
            return False
        if not spec.min_value <= value <= spec.max_value:
            return False
        if spec.param_type in _INTEGER_TYPES and value != int(value):
            return False
        self._values[name] = float(value)
        return True
