"""A simulated autopilot's parameters: its table (names, values, MAVLink types), and PARAM_REQUEST_LIST,
PARAM_REQUEST_READ and PARAM_SET as the autopilots answer them (unknown names get no answer).

`Parameters` is a part of follower.sim.vehicles.mavlink.MavlinkVehicle; an autopilot whose wire
encoding differs (PX4 sends integers bytewise) overrides param_to_wire and param_from_wire.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass

from follower.sim.vehicles.wire import mavlink

INT_TYPES = {mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT16,
             mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32}


@dataclass
class Param:
    value: float
    type: int  # MAV_PARAM_TYPE_*


class Parameters:
    """The parameter table and its protocol (see the module docstring)."""

    NAME: str
    PARAMS: dict[str, tuple[float, int]]  # name -> (default, MAV_PARAM_TYPE_*)

    def _init_params(self, overrides: dict | None) -> None:
        """The table from PARAMS, with `overrides` (ValueError for a name the autopilot lacks)."""
        self.params = {name: Param(float(value), kind) for name, (value, kind) in self.PARAMS.items()}
        for name, value in (overrides or {}).items():
            if name not in self.params:
                raise ValueError(f"{self.NAME} has no simulated parameter {name!r} (known: {', '.join(self.params)})")
            self.params[name].value = float(value)
        self.param_misses: Counter = Counter()

    def param(self, name: str) -> float:
        return self.params[name].value

    def param_to_wire(self, p: Param) -> float:
        return p.value

    def param_from_wire(self, value: float, kind: int) -> float:
        return value

    def _param_value(self, name: str):
        index = list(self.params).index(name)
        p = self.params[name]
        return self.mav.param_value_encode(name.encode(), self.param_to_wire(p), p.type, len(self.params), index)

    def _on_param_request_list(self, msg, now: float) -> None:
        self._outbox.extend(self._param_value(name) for name in self.params)

    @staticmethod
    def _param_name(raw) -> str:
        return (raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")

    def _on_param_request_read(self, msg, now: float) -> None:
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._outbox.append(self._param_value(names[msg.param_index]))
            return
        name = self._param_name(msg.param_id)
        if name in self.params:
            self._outbox.append(self._param_value(name))
        else:
            self.param_misses[name] += 1  # the real autopilots stay silent about unknown names

    def _on_param_set(self, msg, now: float) -> None:
        name = self._param_name(msg.param_id)
        p = self.params.get(name)
        if p is None:
            self.param_misses[name] += 1
            return
        value = self.param_from_wire(msg.param_value, p.type)
        if not math.isfinite(value):
            self.rejected += 1
        else:
            p.value = float(round(value)) if p.type in INT_TYPES else value
        self._outbox.append(self._param_value(name))  # the answer carries the value now in force


def param_int_bytewise(value: float) -> float:
    """PX4's encoding of an integer parameter: its int32 bytes in the float field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def param_int_from_bytewise(value: float) -> float:
    return float(struct.unpack("<i", struct.pack("<f", value))[0])
