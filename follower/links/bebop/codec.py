"""ARSDK3 on the wire, sans-IO: ARNetworkAL frames carrying ARCommands (no sockets, threads or clocks).

ARNetworkAL frame: type u8, buffer id u8, sequence number u8, size u32 LE (the 7-byte header
included), payload; a UDP datagram holds one or more frames back to back. Frame types: ACK 1,
DATA 2, LOW_LATENCY_DATA 3, DATA_WITH_ACK 4. Buffers (Parrot's samples, e.g. BebopDroneDecodeStream):
controller-to-drone 10 (non-ack), 11 (ack), 12 (emergency); drone-to-controller 127 (navdata,
non-ack), 126 (events, ack); 0 ping, 1 pong. A DATA_WITH_ACK frame on buffer B is acknowledged by an
ACK frame on buffer B + 128 whose one-byte payload is the acked sequence number.

ARCommand payload: project u8, class u8, command u16 LE, then the arguments in XML order: u8, i8,
u16, i16, u32, i32, u64, i64, float, double little-endian, string UTF-8 NUL-terminated, enum i32.

`ArNetwork` is one end's state machine (controller or device), in the style of h11/aioquic:
`feed(datagram, now)` returns typed events (a well-formed command not in our table is reported by its
ids) and queues acknowledgements and pongs;
`send(name, now, **args)` queues a command on the buffer the XML assigns; `handle_timer(now)`
resends unacknowledged commands; `datagrams_to_send()` drains what to write. Malformed input never
raises out of `feed`: it is dropped and counted in `counters`.
"""

from __future__ import annotations

import struct
from collections import Counter, deque
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

from follower.links.bebop.commands import BY_IDS, BY_NAME, CommandSpec


class FrameType(IntEnum):
    ACK = 1
    DATA = 2
    LOW_LATENCY_DATA = 3
    DATA_WITH_ACK = 4


HEADER = struct.Struct("<BBBI")
PING_BUFFER, PONG_BUFFER = 0, 1
ACK_OFFSET = 128
C2D_NON_ACK, C2D_ACK, C2D_EMERGENCY = 10, 11, 12
D2C_NAVDATA, D2C_EVENT = 127, 126
MAX_DATAGRAM = 1400  # frames are coalesced up to this size (below a Wi-Fi MTU)

# A sequence number within this many behind the last accepted one is an old duplicate; further back is
# taken as the peer having restarted its counter (ARNetwork's receiver rule).
SEQ_WINDOW = 10

# Acknowledged buffers as Parrot's controllers configure them: (ack timeout s, retries before giving up).
ACK_TIMEOUT, ACK_RETRIES = 0.5, 3
EMERGENCY_TIMEOUT = 0.1  # the emergency buffer resends until acknowledged
MAX_QUEUE = 64  # acknowledged commands waiting their turn per buffer

_FORMATS = {"u8": "B", "i8": "b", "u16": "H", "i16": "h", "u32": "I", "i32": "i", "u64": "Q", "i64": "q",
            "float": "f", "double": "d", "enum": "i"}
_CMD_HEADER = struct.Struct("<BBH")

Role = Literal["controller", "device"]
# Where each XML buffer class goes, per sending role, and what the receiving role reads commands from.
_SEND_BUFFER = {
    "controller": {"NON_ACK": C2D_NON_ACK, "ACK": C2D_ACK, "HIGH_PRIO": C2D_EMERGENCY},
    "device": {"NON_ACK": D2C_NAVDATA, "ACK": D2C_EVENT, "HIGH_PRIO": D2C_EVENT},
}
_RECEIVE_BUFFERS = {"controller": {D2C_NAVDATA, D2C_EVENT}, "device": {C2D_NON_ACK, C2D_ACK, C2D_EMERGENCY}}


class DecodeError(ValueError):
    """A payload that is not a well-formed ARCommand of the layout its ids name."""


# -- frames ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Frame:
    type: int
    buffer: int
    seq: int
    payload: bytes = b""

    def encode(self) -> bytes:
        return HEADER.pack(self.type, self.buffer, self.seq, HEADER.size + len(self.payload)) + self.payload


def parse_datagram(data: bytes) -> tuple[list[Frame], list[str]]:
    """The frames of one datagram and a description of each malformed part (parsing stops at a bad
    size field, since nothing after it can be located)."""
    frames: list[Frame] = []
    problems: list[str] = []
    offset = 0
    while offset < len(data):
        if len(data) - offset < HEADER.size:
            problems.append(f"truncated header: {len(data) - offset} bytes")
            break
        kind, buffer, seq, size = HEADER.unpack_from(data, offset)
        if size < HEADER.size or size > len(data) - offset:
            problems.append(f"bad frame size {size} with {len(data) - offset} bytes left")
            break
        if kind not in FrameType._value2member_map_:
            problems.append(f"unknown frame type {kind}")
        else:
            frames.append(Frame(kind, buffer, seq, bytes(data[offset + HEADER.size: offset + size])))
        offset += size
    return frames, problems


# -- ARCommands ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Command:
    spec: CommandSpec
    args: dict

    @property
    def name(self) -> str:
        return self.spec.name

    def label(self, arg: str) -> str:
        """An enum argument's name (`unknown(N)` for a value the XML does not list)."""
        names = self.spec.enums.get(arg, ())
        value = self.args[arg]
        return names[value] if 0 <= value < len(names) else f"unknown({value})"


def encode_args(args: tuple[tuple[str, str], ...], values: dict) -> bytes:
    out = bytearray()
    for name, kind in args:
        value = values[name]
        if kind == "string":
            out += str(value).encode("utf-8") + b"\0"
        else:
            try:
                out += struct.pack("<" + _FORMATS[kind], value)
            except struct.error as exc:
                raise ValueError(f"argument {name} ({kind}) = {value!r}: {exc}") from None
    return bytes(out)


def decode_args(args: tuple[tuple[str, str], ...], data: bytes) -> dict:
    values: dict = {}
    offset = 0
    for name, kind in args:
        if kind == "string":
            end = data.find(b"\0", offset)
            if end < 0:
                raise DecodeError(f"argument {name}: string without its NUL")
            try:
                values[name] = data[offset:end].decode("utf-8")
            except UnicodeDecodeError:
                raise DecodeError(f"argument {name}: not UTF-8") from None
            offset = end + 1
        else:
            fmt = struct.Struct("<" + _FORMATS[kind])
            if len(data) - offset < fmt.size:
                raise DecodeError(f"argument {name} ({kind}) truncated")
            values[name] = fmt.unpack_from(data, offset)[0]
            offset += fmt.size
    if offset != len(data):
        raise DecodeError(f"{len(data) - offset} bytes after the last argument")
    return values


def encode_command(name: str, **args) -> bytes:
    """The ARCommand payload of `name` (project.Class.Command) with its arguments by name."""
    spec = BY_NAME[name]
    missing = {a for a, _ in spec.args} ^ set(args)
    if missing:
        raise ValueError(f"{name}: arguments {sorted(missing)} missing or unknown")
    return _CMD_HEADER.pack(*spec.ids) + encode_args(spec.args, args)


def decode_command(payload: bytes) -> Command | tuple[int, int, int]:
    """The command, or its ids when it is not in our table (a well-formed command we do not read).
    Raises DecodeError on a payload that cannot be one."""
    if len(payload) < _CMD_HEADER.size:
        raise DecodeError(f"command of {len(payload)} bytes, shorter than its 4-byte header")
    ids = _CMD_HEADER.unpack_from(payload)
    spec = BY_IDS.get(ids)
    if spec is None:
        return ids
    try:
        return Command(spec, decode_args(spec.args, payload[_CMD_HEADER.size:]))
    except DecodeError as exc:
        raise DecodeError(f"{spec.name}: {exc}") from None


# -- events ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CommandReceived:
    command: Command
    buffer: int


@dataclass(frozen=True, slots=True)
class UnknownCommandReceived:
    """A well-formed command that is not in our table (a sensor state, the Wi-Fi signal, ...)."""

    ids: tuple[int, int, int]  # project, class, command
    buffer: int


@dataclass(frozen=True, slots=True)
class Acknowledged:
    name: str
    tries: int


@dataclass(frozen=True, slots=True)
class SendFailed:
    name: str
    tries: int


@dataclass(frozen=True, slots=True)
class PongReceived:
    rtt: float  # s, from our ping's timestamp


Event = CommandReceived | UnknownCommandReceived | Acknowledged | SendFailed | PongReceived


@dataclass
class _Pending:
    name: str
    payload: bytes
    seq: int = 0
    tries: int = 0
    deadline: float = 0.0


class ArNetwork:
    """One end of an ARSDK3 connection; see the module docstring."""

    def __init__(self, role: Role, counters: Counter[str] | None = None):
        self.role = role
        self.counters: Counter[str] = Counter() if counters is None else counters  # shareable across sessions
        self.last_problem = ""
        self._send_seq: dict[int, int] = {}
        self._last_received: dict[int, int] = {}
        self._queues: dict[int, deque[_Pending]] = {}
        self._in_flight: dict[int, _Pending] = {}
        self._out: list[bytes] = []

    # -- receiving -----------------------------------------------------------------------------

    def feed(self, data: bytes, now: float) -> list[Event]:
        """Events from one received datagram. Never raises: bad parts are dropped and counted."""
        frames, problems = parse_datagram(data)
        for problem in problems:
            self._drop("malformed_frames", problem)
        events: list[Event] = []
        for frame in frames:
            try:
                events.extend(self._on_frame(frame, now))
            except DecodeError as exc:
                self._drop("malformed_commands", str(exc))
        return events

    def _on_frame(self, frame: Frame, now: float) -> list[Event]:
        if frame.type == FrameType.ACK:
            return self._on_ack(frame, now)
        if frame.buffer == PING_BUFFER:
            self._emit(Frame(FrameType.DATA, PONG_BUFFER, self._next_seq(PONG_BUFFER), frame.payload))
            self.counters["pings_answered"] += 1
            return []
        if frame.buffer == PONG_BUFFER:
            if len(frame.payload) != 16:
                raise DecodeError(f"pong of {len(frame.payload)} bytes, not our 16-byte timestamp")
            sec, nsec = struct.unpack("<qq", frame.payload)
            return [PongReceived(now - (sec + nsec * 1e-9))]
        if frame.type == FrameType.DATA_WITH_ACK:  # acknowledged even when a duplicate: our ack may have been lost
            ack_buffer = (frame.buffer + ACK_OFFSET) & 0xFF
            self._emit(Frame(FrameType.ACK, ack_buffer, self._next_seq(ack_buffer), bytes([frame.seq])))
        if frame.buffer not in _RECEIVE_BUFFERS[self.role]:
            self._drop("unexpected_buffer", f"frame on buffer {frame.buffer}")
            return []
        if not self._is_new(frame.buffer, frame.seq):
            self.counters["duplicates"] += 1
            return []
        decoded = decode_command(frame.payload)
        if isinstance(decoded, tuple):
            self.counters["unknown_commands"] += 1
            return [UnknownCommandReceived(decoded, frame.buffer)]
        self.counters["commands_received"] += 1
        return [CommandReceived(decoded, frame.buffer)]

    def _on_ack(self, frame: Frame, now: float) -> list[Event]:
        if len(frame.payload) != 1:
            raise DecodeError(f"ack with a {len(frame.payload)}-byte payload")
        buffer = (frame.buffer - ACK_OFFSET) & 0xFF
        pending = self._in_flight.get(buffer)
        if pending is None or pending.seq != frame.payload[0]:
            self.counters["unexpected_acks"] += 1
            return []
        del self._in_flight[buffer]
        self._start_next(buffer, now)
        self.counters["acknowledged"] += 1
        return [Acknowledged(pending.name, pending.tries)]

    def _is_new(self, buffer: int, seq: int) -> bool:
        last = self._last_received.get(buffer)
        if last is not None and not 0 < (seq - last) & 0xFF < 256 - SEQ_WINDOW:
            return False
        self._last_received[buffer] = seq
        return True

    def _drop(self, counter: str, problem: str) -> None:
        self.counters[counter] += 1
        self.last_problem = problem

    # -- sending -------------------------------------------------------------------------------

    def send(self, name: str, now: float, **args) -> None:
        """Queue a command on the buffer its XML entry names; acknowledged buffers send one at a time."""
        spec = BY_NAME[name]
        payload = encode_command(name, **args)
        buffer = _SEND_BUFFER[self.role][spec.buffer]
        if spec.buffer == "NON_ACK":
            self._emit(Frame(FrameType.DATA, buffer, self._next_seq(buffer), payload))
            return
        queue = self._queues.setdefault(buffer, deque())
        if len(queue) >= MAX_QUEUE:
            queue.popleft()
            self._drop("queue_overflow", f"{name}: acknowledged queue on buffer {buffer} full, oldest dropped")
        queue.append(_Pending(name, payload))
        if buffer not in self._in_flight:
            self._start_next(buffer, now)

    def ping(self, now: float) -> None:
        """A ping carrying our timestamp (a 64-bit struct timespec); the peer echoes it as a pong."""
        sec = int(now // 1)
        payload = struct.pack("<qq", sec, int((now - sec) * 1e9))
        self._emit(Frame(FrameType.DATA, PING_BUFFER, self._next_seq(PING_BUFFER), payload))

    def next_timer(self) -> float | None:
        """When handle_timer next has something to resend (None: nothing waits for an ack)."""
        return min((p.deadline for p in self._in_flight.values()), default=None)

    def handle_timer(self, now: float) -> list[Event]:
        events: list[Event] = []
        for buffer, pending in list(self._in_flight.items()):
            if now < pending.deadline:
                continue
            spec = BY_NAME[pending.name]
            if not spec.retry_forever and spec.buffer != "HIGH_PRIO" and pending.tries > ACK_RETRIES:
                del self._in_flight[buffer]
                self._drop("send_failed", f"{pending.name} not acknowledged after {pending.tries} tries")
                events.append(SendFailed(pending.name, pending.tries))
                self._start_next(buffer, now)
                continue
            self.counters["retries"] += 1
            self._transmit(buffer, pending, now)
        return events

    def datagrams_to_send(self) -> list[bytes]:
        out, self._out = self._out, []
        datagrams: list[bytes] = []
        for frame in out:
            if datagrams and len(datagrams[-1]) + len(frame) <= MAX_DATAGRAM:
                datagrams[-1] += frame
            else:
                datagrams.append(frame)
        return datagrams

    @property
    def waiting(self) -> int:
        """Acknowledged commands not yet acknowledged (in flight or queued)."""
        return len(self._in_flight) + sum(len(q) for q in self._queues.values())

    def _start_next(self, buffer: int, now: float) -> None:
        queue = self._queues.get(buffer)
        if queue:
            pending = queue.popleft()
            pending.seq = self._next_seq(buffer)
            self._in_flight[buffer] = pending
            self._transmit(buffer, pending, now)

    def _transmit(self, buffer: int, pending: _Pending, now: float) -> None:
        pending.tries += 1
        timeout = EMERGENCY_TIMEOUT if BY_NAME[pending.name].buffer == "HIGH_PRIO" else ACK_TIMEOUT
        pending.deadline = now + timeout
        self._emit(Frame(FrameType.DATA_WITH_ACK, buffer, pending.seq, pending.payload))

    def _next_seq(self, buffer: int) -> int:
        seq = self._send_seq.get(buffer, -1) + 1 & 0xFF
        self._send_seq[buffer] = seq
        return seq

    def _emit(self, frame: Frame) -> None:
        self._out.append(frame.encode())
