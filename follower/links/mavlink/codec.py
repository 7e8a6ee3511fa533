"""Sans-IO MAVLink 2 codec: bytes in -> typed pymavlink messages out; messages in -> bytes out.

No sockets, threads or clocks. Framing is ours; checksums, lengths and field unpacking are pymavlink's
generated `MAVLink.decode` (ardupilotmega dialect). The framer never trusts a start byte: a candidate
frame that fails is dropped, counted, and the search resumes one byte after its start, so a corrupt or
truncated frame costs only itself and never the valid frames behind it.

Datagram transports (UDP) feed with `datagram=True`: MAVLink never splits a frame across datagrams, so
whatever is left incomplete at the end of one is a truncated frame, not the start of the next datagram.
Stream transports (TCP, serial) keep an incomplete tail until more bytes arrive (so a start byte in line
noise can hold back the frames behind it until its announced length, at most 280 bytes, has arrived).
Signed frames are accepted without checking the signature: no signing key is configured.

This is the one place that configures pymavlink (MAVLink 2, ardupilotmega dialect, before any import of
it); the rest of the package imports `mavlink` and `mavutil` from here.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "ardupilotmega"

from pymavlink import mavutil  # noqa: E402  (needs the environment above)
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

__all__ = ["Codec", "DROP_REASONS", "mavlink", "mavutil"]

COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER

_STX2 = mavlink.PROTOCOL_MARKER_V2
_STX1 = mavlink.PROTOCOL_MARKER_V1
_HEADER2 = mavlink.HEADER_LEN_V2  # including the start byte
_HEADER1 = mavlink.HEADER_LEN_V1
_CHECKSUM = 2
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED

# Why frames are dropped; each is a counter.
DROP_REASONS = (
    "crc",  # checksum mismatch (also what a start byte inside garbage, or a frame cut short on a stream, gives)
    "length",  # valid checksum but a length field beyond the message's own size
    "truncated",  # a datagram ended inside the frame
    "flags",  # unknown incompatibility flags: a frame we cannot interpret
    "unknown_id",  # a message id our dialect does not define (its checksum cannot be checked)
    "mavlink1",  # a valid MAVLink 1 frame: this link speaks MAVLink 2 only
    "malformed",  # checksum fine but pymavlink could not unpack the payload
    "unbound",  # before the vehicle's first HEARTBEAT told us which system it is
    "other_system",  # from a system other than the vehicle we bound to
)


class Codec:
    """One vehicle's MAVLink stream. `vehicle` is (system, component) of the autopilot, bound by the first
    HEARTBEAT from an autopilot (autopilot field not MAV_AUTOPILOT_INVALID); None until then."""

    def __init__(self, system_id: int, component_id: int = COMPANION_COMPONENT):
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._buffer = bytearray()
        self.vehicle: tuple[int, int] | None = None
        self.frames = 0  # valid messages returned
        self.sent = 0
        self.garbage_bytes = 0  # bytes skipped while looking for a start byte
        self.dropped = dict.fromkeys(DROP_REASONS, 0)

    def counters(self) -> dict:
        return {
            "frames": self.frames,
            "sent": self.sent,
            "garbage_bytes": self.garbage_bytes,
            "dropped": sum(self.dropped.values()),
            **{f"dropped_{k}": v for k, v in self.dropped.items()},
        }

    # -- receive ----------------------------------------------------------------------------------

    def feed(self, data: bytes, *, datagram: bool = False) -> list:
        """Messages decoded from `data` (plus any tail kept from before). Never raises."""
        buf = self._buffer
        buf += data
        out = []
        i, n = 0, len(buf)
        starts = _Starts(buf)
        while i < n:
            start = starts.next(i)
            self.garbage_bytes += start - i
            i = start
            if i >= n:
                break
            total = _frame_length(buf, i, n)
            if total is None or i + total > n:
                if not datagram:
                    break  # wait for the rest on a stream
                self.dropped["truncated"] += 1
                i += 1
                continue
            reason, message = self._decode(buf[i : i + total])
            if reason is None:
                i += total
                if self._admit(message):
                    self.frames += 1
                    out.append(message)
                continue
            self.dropped[reason] += 1
            # A checksum that held proves a genuine frame: skip it whole. Otherwise resync.
            i += total if reason in ("length", "mavlink1") else 1
        del buf[:i]
        return out

    def _decode(self, frame: bytearray) -> tuple[str | None, object]:
        if frame[0] == _STX2 and frame[2] & ~_SIGNED:
            return "flags", None
        try:
            message = self._mav.decode(frame)
        except mavlink.MAVError as exc:
            return ("crc" if "CRC" in exc.message else "malformed"), None
        except Exception:  # pymavlink's unpacking on hostile bytes: never let it out of the loop
            return "malformed", None
        if isinstance(message, mavlink.MAVLink_unknown):
            return "unknown_id", None
        if frame[0] == _STX1:
            return "mavlink1", None
        if frame[1] > type(message).unpacker.size:
            return "length", None
        return None, message

    def _admit(self, message) -> bool:
        source = message.get_srcSystem()
        if self.vehicle is None:
            if message.get_type() == "HEARTBEAT" and message.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.vehicle = (source, message.get_srcComponent())
                return True
            self.dropped["unbound"] += 1
            return False
        if source == self.vehicle[0]:
            return True
        self.dropped["other_system"] += 1
        return False

    # -- send -------------------------------------------------------------------------------------

    def encode(self, message) -> bytes:
        """Bytes of `message` from our system and component, with the next sequence number."""
        data = message.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.sent += 1
        return bytes(data)


class _Starts:
    """Where the next start byte (either version) is, remembering each search so that long garbage
    with many of one marker and none of the other is not rescanned to its end at every step."""

    def __init__(self, buf: bytearray):
        self._buf = buf
        self._at = {_STX2: -1, _STX1: -1}  # last answer per marker; len(buf) means none left

    def next(self, i: int) -> int:
        for marker, at in self._at.items():
            if at < i:
                found = self._buf.find(marker, i)
                self._at[marker] = len(self._buf) if found < 0 else found
        return min(self._at.values())


def _frame_length(buf: bytearray, i: int, n: int) -> int | None:
    """The whole frame's length from its header, or None while the header is incomplete."""
    if buf[i] == _STX2:
        if n - i < 3:
            return None
        signature = _SIGNATURE if buf[i + 2] & _SIGNED else 0
        return _HEADER2 + buf[i + 1] + _CHECKSUM + signature
    if n - i < 2:
        return None
    return _HEADER1 + buf[i + 1] + _CHECKSUM
