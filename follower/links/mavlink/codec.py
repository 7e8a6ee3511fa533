"""Sans-IO MAVLink 2 codec: bytes in -> typed pymavlink messages out; messages in -> bytes out.

No sockets, threads or clocks. Framing is ours; checksums, lengths and field unpacking are pymavlink's
generated `MAVLink.decode` (ardupilotmega dialect). The framer never trusts a start byte: a candidate
frame that fails is dropped, counted, and the search resumes one byte after its start, so a corrupt or
truncated frame costs only itself and never the valid frames behind it.

Datagram transports (UDP) feed with `datagram=True`: MAVLink never splits a frame across datagrams, so
whatever is left incomplete at the end of one is a truncated frame, not the start of the next datagram.
Stream transports (TCP, serial) keep an incomplete tail until more bytes arrive (so a start byte in line
noise can hold back the frames behind it until its announced length, at most 280 bytes, has arrived).
Signing (MAVLink 2 message signing, with a 32-byte secret key): when a key is given, every frame we
send is signed, and a received frame counts only if it is signed with that key and its timestamp moves
forward on its stream (link id, system, component); unsigned, wrongly signed and replayed frames are
dropped and counted. The signature is checked here rather than by pymavlink's decoder, which records a
stream's timestamp before it has checked the signature (so one forged frame with a far-future timestamp
would make every genuine frame after it look replayed).

The vehicle's system and component ids are configured, never learnt from whoever speaks first: frames
from any other system are dropped (the link sorts the vehicle's components).

This is the one place that configures pymavlink (MAVLink 2, ardupilotmega dialect, before any import of
it); the rest of the package imports `mavlink` and `mavutil` from here.
"""

from __future__ import annotations

import hashlib
import hmac
import os

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "ardupilotmega"

from pymavlink import mavutil  # noqa: E402  (needs the environment above)
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

__all__ = ["Codec", "DROP_REASONS", "KEY_BYTES", "mavlink", "mavutil", "signing_timestamp"]

COMPANION_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER

_STX2 = mavlink.PROTOCOL_MARKER_V2
_STX1 = mavlink.PROTOCOL_MARKER_V1
_HEADER2 = mavlink.HEADER_LEN_V2  # including the start byte
_HEADER1 = mavlink.HEADER_LEN_V1
_CHECKSUM = 2
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
KEY_BYTES = 32  # a MAVLink signing key
_SIGNING_EPOCH = 1420070400  # 2015-01-01 UTC: signing timestamps count 10 us from here
_NEW_STREAM_SLACK = 6_000_000  # a new stream's first timestamp may lag ours by at most a minute (the standard)

# Why frames are dropped; each is a counter.
DROP_REASONS = (
    "crc",  # checksum mismatch (also what a start byte inside garbage, or a frame cut short on a stream, gives)
    "length",  # valid checksum but a length field beyond the message's own size
    "truncated",  # a datagram ended inside the frame
    "flags",  # unknown incompatibility flags: a frame we cannot interpret
    "unknown_id",  # a message id our dialect does not define (its checksum cannot be checked)
    "mavlink1",  # a valid MAVLink 1 frame: this link speaks MAVLink 2 only
    "malformed",  # checksum fine but pymavlink could not unpack the payload
    "other_system",  # from a system other than the configured vehicle's
    "unsigned",  # signing is on and the frame carries no signature
    "bad_signature",  # signed, but not with our key (a forgery, or a vehicle with another key)
    "replayed",  # a valid signature with a timestamp its stream has already passed (a replay)
)


def signing_timestamp(unix_time: float) -> int:
    """A signing timestamp (10 us units since 2015) for a wall-clock time, as the standard asks."""
    return max(0, int((unix_time - _SIGNING_EPOCH) * 100_000))


class Codec:
    """One vehicle's MAVLink stream, from our (system_id, component_id). `vehicle` is the configured
    (system, component) of the autopilot. `key` (32 bytes) turns signing on; `timestamp` is then where
    our signatures' timestamps start (signing_timestamp(time.time()): later than any we sent before)."""

    def __init__(self, system_id: int, component_id: int = COMPANION_COMPONENT, *,
                 vehicle: tuple[int, int] = (1, 1), key: bytes | None = None, timestamp: int = 0):
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser = mavlink.MAVLink(None)  # without the key: pymavlink's own signature check stays out
        if key is not None:
            if len(key) != KEY_BYTES:
                raise ValueError(f"a MAVLink signing key has {KEY_BYTES} bytes, not {len(key)}")
            self._mav.signing.secret_key = bytes(key)
            self._mav.signing.sign_outgoing = True
            self._mav.signing.timestamp = int(timestamp)
        self._key = None if key is None else bytes(key)
        self._streams: dict[tuple[int, int, int], int] = {}  # (link id, system, component) -> last timestamp
        self._buffer = bytearray()
        self.vehicle = (int(vehicle[0]), int(vehicle[1]))
        self.frames = 0  # valid messages returned
        self.sent = 0
        self.garbage_bytes = 0  # bytes skipped while looking for a start byte
        self.dropped = dict.fromkeys(DROP_REASONS, 0)

    @property
    def signing(self) -> bool:
        return self._key is not None

    def counters(self) -> dict:
        return {
            "signing": self.signing,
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
            if reason in _SIGNATURE_REASONS:  # a genuine frame, only not ours to trust: skip it whole
                self.dropped[reason] += 1
                i += total
                continue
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
            message = self._parser.decode(frame)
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
        if self._key is not None:
            return self._check_signature(frame), message
        return None, message

    def _check_signature(self, frame: bytearray) -> str | None:
        """None when `frame` (checksum valid) is signed with our key and new on its stream."""
        if not frame[2] & _SIGNED:
            return "unsigned"
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return "bad_signature"
        stream = (frame[-13], frame[5], frame[6])
        timestamp = int.from_bytes(frame[-12:-6], "little")
        last = self._streams.get(stream)
        if timestamp <= (last if last is not None else self._mav.signing.timestamp - _NEW_STREAM_SLACK - 1):
            return "replayed"
        self._streams[stream] = timestamp  # only now: a frame without the key moves no stream
        self._mav.signing.timestamp = max(self._mav.signing.timestamp, timestamp)
        return None

    def _admit(self, message) -> bool:
        if message.get_srcSystem() == self.vehicle[0]:
            return True
        self.dropped["other_system"] += 1
        return False

    # -- send -------------------------------------------------------------------------------------

    def encode(self, message) -> bytes:
        """Bytes of `message` from our system and component, with the next sequence number (signed when
        signing is on)."""
        data = message.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.sent += 1
        return bytes(data)


_SIGNATURE_REASONS = frozenset({"unsigned", "bad_signature", "replayed"})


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
