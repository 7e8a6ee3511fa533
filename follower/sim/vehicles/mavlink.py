"""What the simulated ArduPilot and PX4 vehicles share: the MAVLink side of an autopilot.

`MavlinkVehicle` is sans-IO: `receive(datagram, now)` feeds it bytes, `update(now)` runs the autopilot
(modes, timeouts, the loops that turn setpoints into the world's autopilot-level target) and
`outgoing(now)` returns the datagrams due (heartbeat, requested streams, acknowledgements), so a test
can drive it with plain numbers. `run()` is the thin asyncio shell around it on a loopback UDP socket.

It is made of one part per concept, each in its own module, which the autopilots (follower.sim.vehicles
.ardupilot, .px4) complete and override:

- this module: the protocol (decoding, signing, time sync, the setpoints received, fault injection),
  the vehicle's update and its asyncio shell;
- follower.sim.vehicles.modes (`ModesAndActions`): modes, arming, the MAV_CMDs and their answers;
- follower.sim.vehicles.telemetry (`Telemetry`): the HEARTBEAT and the streams, and when each is due;
- follower.sim.vehicles.parameters (`Parameters`): the parameter table and its protocol;
- follower.sim.vehicles.guidance (`Guidance`): the loops an autopilot closes around the world's drone;
- follower.sim.vehicles.wire: the dialect, the vehicle's ids, frames and units.

Signing, as the autopilots do it: SETUP_SIGNING addressed to us installs its key (all zeros: signing
off). From then on everything we send is signed, and only frames signed with the key are acted on;
others are counted (`unsigned`). A vehicle with a key takes a new SETUP_SIGNING only signed with it.

The codec is pymavlink's generated MAVLink object, used directly: independent of the companion-side
adapter in follower.links.mavlink, so the two sides of the wire check each other.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import logging
import math
import socket
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from follower.sim.drone import DroneParams
from follower.sim.vehicles.guidance import Guidance
from follower.sim.vehicles.modes import ModesAndActions
from follower.sim.vehicles.parameters import Parameters
from follower.sim.vehicles.telemetry import Telemetry
from follower.sim.vehicles.wire import COMPONENT_ID, SYSTEM_ID, mavlink

log = logging.getLogger(__name__)

UPDATE_PERIOD = 0.01  # s between autopilot updates in run()
LANDED_AFTER = 0.7  # s on the floor before the land detector says landed

# The airframe under a MAVLink autopilot: a quick attitude loop; the autopilot limits lean, speeds and
# rates itself, so the model's own limits are wide.
AIRFRAME = DroneParams(max_tilt=math.radians(70), tau_tilt=0.12, latency=0.02, tau_vz=0.3, vz_max=3.0,
                       tau_wz=0.12, wz_max=3.5)

# Fault injection (`MavlinkVehicle.inject`, from the side channel): the odometry fault and its modes.
ODOMETRY_FAULT_MODES = ("stop", "freeze")
ODOMETRY_MESSAGES = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
MAX_FAULT_S = 30.0
SIGNING_EPOCH = 1420070400  # 2015-01-01 UTC: signing timestamps count 10 us from here


# -- addresses ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Address:
    """`udpin:HOST:PORT` listens and answers the last sender; `udpout:HOST:PORT` sends there (SITL's --out)."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_address(text: str) -> Address:
    """A pymavlink-style connection string, loopback only; ValueError with the reason otherwise."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout"):
        raise ValueError(f"{text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    kind, host, port_text = parts
    host = "127.0.0.1" if host == "localhost" else host
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise ValueError(f"{text!r}: a simulated vehicle serves loopback only (127.0.0.1)")
    if not port_text.isdigit() or not (0 if kind == "udpin" else 1) <= int(port_text) <= 65535:
        raise ValueError(f"{text!r}: port must be a number in 1..65535 (0 for any, udpin only)")
    return Address(kind, host, int(port_text))


def bound_socket(address: Address, name: str | None = None) -> socket.socket:
    """A non-blocking UDP socket bound for `address` (udpin: its port; udpout: any port), or an OSError
    that names it (`name`, default the address)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        sock.bind((address.host, address.port if address.kind == "udpin" else 0))
    except OSError as exc:
        sock.close()
        raise OSError(f"{name or address}: {exc.strerror or exc}") from exc
    return sock


class _Parser(mavlink.MAVLink):
    """pymavlink's parser, with the signature checked before a stream's timestamp is recorded, as the
    autopilots' C library does (pymavlink records it first, so one forged frame with a far-future
    timestamp would make every genuine frame after it look replayed)."""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        expected = hashlib.sha256(self.signing.secret_key + msgbuf[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


# -- the vehicle ----------------------------------------------------------------------------------


class MavlinkVehicle(ModesAndActions, Telemetry, Parameters, Guidance):
    """One autopilot (system 1, component 1) on one MAVLink link. Subclasses give the autopilot's
    modes, parameters, commands and `control()`; this class and its parts do the protocol and the
    bookkeeping (see the module docstring)."""

    NAME: str

    def __init__(self, world, listen: str, *, ekf_origin_delay: float = 0.0, params: dict | None = None,
                 clock_rate: float = 1.0, spool_up: float = 0.0, signing_key: bytes | None = None):
        self.world = world
        self.address = parse_address(listen)
        if not (math.isfinite(ekf_origin_delay) and ekf_origin_delay >= 0.0):
            raise ValueError(f"ekf_origin_delay must be a non-negative number of seconds, not {ekf_origin_delay!r}")
        if not (math.isfinite(clock_rate) and 0.5 <= clock_rate <= 2.0):
            raise ValueError(f"clock_rate must be a number in [0.5, 2], not {clock_rate!r}")
        if not (math.isfinite(spool_up) and 0.0 <= spool_up <= 30.0):
            raise ValueError(f"spool_up must be a number of seconds in [0, 30], not {spool_up!r}")
        self.ekf_origin_delay = float(ekf_origin_delay)
        # The vehicle's clock (time_boot_ms, TIMESYNC) against the world's: a simulator in lockstep on a
        # loaded host runs slow (PX4 SIH ran at 0.990-0.994 of the wall clock).
        self.clock_rate = float(clock_rate)
        self.spool_up = float(spool_up)  # s after arming before the motors lift (ArduCopter SITL: 3.3 s)
        self._init_params(params)
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        if signing_key is not None:  # as if installed by SETUP_SIGNING before this run (autopilots keep it)
            if len(signing_key) != 32:
                raise ValueError(f"a signing key has 32 bytes, not {len(signing_key)}")
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = bytes(signing_key), True
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH) * 100_000)  # 10 us since 2015
        self.socket = bound_socket(self.address)  # now, so a bad or busy address fails at construction

        self._init_modes()
        self.landed = world.on_ground
        self._init_guidance()
        self._ground_since: float | None = 0.0 if self.landed else None
        self._last_update: float | None = None
        self._init_streams()
        self._outbox: list = []

        self.received: Counter = Counter()  # message type -> count
        self.malformed = 0  # undecodable bytes (bad CRC, truncated, garbage), datagrams or parts of them
        self.rejected = 0  # decoded but unusable (non-finite fields, unknown enum values, bad lengths)
        self.unsigned = 0  # frames dropped because signing is on and they were not signed with its key
        self.setpoint: dict | None = None  # the last setpoint message, as received
        self.setpoint_time: float | None = None
        self.odometry_fault: dict | None = None  # see inject(): mode, until, and the frozen messages
        self.handlers = {
            "HEARTBEAT": lambda msg, now: None,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "SETUP_SIGNING": self._on_setup_signing,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "SET_ATTITUDE_TARGET": self._on_setpoint,
        }

    # -- the autopilot, for subclasses -------------------------------------------------------------

    def control(self, now: float, dt: float) -> np.ndarray:
        """The world's autopilot-level target (ax, ay, vz, wz) for this instant, in the yaw frame."""
        raise NotImplementedError

    def setpoint_received(self, msg, now: float) -> None:
        raise NotImplementedError

    # -- state -------------------------------------------------------------------------------------

    @property
    def state(self):
        return self.world.flight.drone.state

    def has_position(self, now: float) -> bool:
        return now >= self.ekf_origin_delay

    @property
    def airborne(self) -> bool:
        return not self.landed

    def clock(self) -> float:
        """The vehicle's time: that of its last update (tests may drive it on their own clock)."""
        return self._last_update if self._last_update is not None else self.world.now()

    # -- sans-IO interface -------------------------------------------------------------------------

    def receive(self, datagram: bytes, now: float) -> None:
        """Decode one datagram and act on every message in it; bad bytes are dropped and counted."""
        parser = _Parser(None)  # one per datagram: a truncated message cannot swallow the next
        parser.robust_parsing = True
        parser.signing = self.mav.signing  # one signing state (key, stream timestamps) for the link
        try:
            messages = parser.parse_buffer(datagram) or []
        except Exception:  # pymavlink may raise on odd input despite robust parsing
            self.malformed += 1
            return
        if parser.buf_len() > 0:
            self.malformed += 1  # a message cut short at the end of the datagram
        for msg in messages:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if self.signing and "signature" in getattr(msg, "reason", ""):
                    self.unsigned += 1
                else:
                    self.malformed += 1
                continue
            self.received[kind] += 1
            handler = self.handlers.get(kind)
            if handler is None or not self._for_us(msg):
                continue
            try:
                handler(msg, now)
            except ValueError as exc:  # a value no autopilot would accept: drop it
                self.rejected += 1
                log.debug("%s dropped: %s", kind, exc)
            except Exception:  # our bug: say so, and keep serving
                self.rejected += 1
                log.exception("%s from %s dropped", kind, msg.get_srcSystem())

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def _on_setup_signing(self, msg, now: float) -> None:
        if msg.target_system != SYSTEM_ID or msg.target_component not in (0, COMPONENT_ID):
            return
        key = bytes(msg.secret_key)
        signing = self.mav.signing
        if not any(key):
            signing.secret_key, signing.sign_outgoing = None, False
            log.info("signing off")
            return
        signing.secret_key, signing.sign_outgoing = key, True
        signing.timestamp = max(signing.timestamp, int(msg.initial_timestamp))
        signing.stream_timestamps.clear()
        log.info("signing on")

    def update(self, now: float) -> None:
        """Run the autopilot up to `now`: land detection, automatic disarm, the modes' loops."""
        dt = 0.0 if self._last_update is None else now - self._last_update
        if self._last_update is not None and dt <= 0.0:
            return
        self._last_update = now
        on_ground = self.world.on_ground
        if not on_ground:
            self._ground_since = None
            self.landed = False
        elif self._ground_since is None:
            self._ground_since = now
        elif now - self._ground_since >= LANDED_AFTER:
            self.landed = True
        if self.home is None and self.has_position(now):
            self.home = self.state.position.copy()  # home is where it first knew its position (reset at arming)
        if not self.armed:
            self.world.command(np.zeros(4))
            return
        self.flew = self.flew or not on_ground
        if now - self.armed_at < self.spool_up:  # the motors are spooling up: no lift yet
            self.world.command(np.zeros(4))
            return
        u = self.control(now, dt)
        self.world.command(u)
        delay = self.auto_disarm_delay()
        if not self.landed or u[2] > 0.0:  # flying, or asked to climb off the floor
            self._idle_since = None
        elif self._idle_since is None:
            self._idle_since = now
        elif now - self._idle_since >= delay:
            self.disarm(now, reason="Disarming: landed")

    def _pack(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    @staticmethod
    def _for_us(msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, SYSTEM_ID)

    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock
            self._outbox.append(self.mav.timesync_encode(int(self.clock_rate * now * 1e9), msg.ts1))

    def _on_setpoint(self, msg, now: float) -> None:
        self.setpoint = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        self.setpoint["type"] = msg.get_type()
        self.setpoint_time = now
        self.world.received(self.setpoint["type"], self.setpoint)
        self.setpoint_received(msg, now)

    # -- what tests and the pilot see --------------------------------------------------------------

    def truth_extra(self) -> dict:
        return {
            "autopilot": self.NAME,
            "mode": self.mode,
            "armed": self.armed,
            "landed": self.landed,
            "received": dict(self.received),
            "commands": {str(k): v for k, v in self.commands.items()},
            "requests": dict(self.requests),
            "acks": list(self.acks),
            "malformed": self.malformed,
            "rejected": self.rejected,
            "signing": self.signing,
            "unsigned": self.unsigned,
            "setpoint": self.setpoint,
            "setpoint_time": self.setpoint_time,
            "streams": {str(m): round(1.0 / i, 3) for m, i in self.intervals.items()},
            "statustext": list(self.statustexts),
            "params": {name: p.value for name, p in self.params.items()},
            "param_misses": dict(self.param_misses),
            "odometry_fault": None if self.odometry_fault is None else
            {k: v for k, v in self.odometry_fault.items() if k != "frozen"},
        }

    def inject(self, fault: str, request: dict) -> tuple[bool, str]:
        """A fault for the hardware-in-the-loop tests (the side channel's "fault" request); it ends by itself.

        "freeze_odometry", {"seconds": S, "mode": "stop" | "freeze"}:
        - "stop" (default): the estimator loses its position for S seconds: no LOCAL_POSITION_NED (nor
          GLOBAL_POSITION_INT, HOME_POSITION), while ATTITUDE goes on. This is what both real autopilots
          do with a failed or stuck estimator: ArduPilot sends LOCAL_POSITION_NED only while the EKF gives a
          position (stamped with the time of sending, never replayed), PX4 only on a new estimator output.
        - "freeze": ATTITUDE and LOCAL_POSITION_NED keep streaming at their rates with the contents and
          time_boot_ms they had at the onset, as a wedged bridge or a stuck estimator that republishes its
          last output would; only their time stamps show the daemon that they are old.
        """
        if fault != "freeze_odometry":
            return False, f"unknown vehicle fault {fault!r}; one of freeze_odometry"
        seconds, mode = request.get("seconds", 1.0), request.get("mode", "stop")
        if not isinstance(seconds, (int, float)) or isinstance(seconds, bool) or not 0 < seconds <= MAX_FAULT_S:
            return False, f"seconds must be a number in (0, {MAX_FAULT_S:g}], got {seconds!r}"
        if mode not in ODOMETRY_FAULT_MODES:
            return False, f"mode must be one of {', '.join(ODOMETRY_FAULT_MODES)}, got {mode!r}"
        now = self.world.now()
        frozen = {m: self.message(m, now) for m in ODOMETRY_MESSAGES} if mode == "freeze" else {}
        self.odometry_fault = {"mode": mode, "since": now, "until": now + float(seconds),
                               "frozen": {m: msg for m, msg in frozen.items() if msg is not None}}
        log.info("vehicle fault: odometry %s for %g s", mode, seconds)
        return True, f"odometry {'stopped' if mode == 'stop' else 'frozen'} for {seconds:g} s"

    # -- asyncio shell -----------------------------------------------------------------------------

    async def run(self, mirrors: tuple[str, ...] = ()) -> None:
        """Serve the link on its UDP socket until cancelled. Each of `mirrors` (udpout:HOST:PORT) is a
        second endpoint, as a real autopilot has several (SITL's --out, PX4's 14550 and 14540): it gets
        every datagram the vehicle sends, and what it sends back is handled like any other datagram."""
        loop = asyncio.get_running_loop()
        endpoints: list[_Datagrams] = []
        shell = _Datagrams(self, endpoints, answer_last_sender=self.address.kind == "udpin")
        if self.address.kind == "udpout":
            shell.peer = (self.address.host, self.address.port)
        transports = [(await loop.create_datagram_endpoint(lambda: shell, sock=self.socket))[0]]
        try:
            for text in mirrors:
                mirror = parse_mirror(text)
                endpoint = _Datagrams(self, endpoints, peer=(mirror.host, mirror.port))
                transport, _ = await loop.create_datagram_endpoint(lambda e=endpoint: e, local_addr=(mirror.host, 0))
                transports.append(transport)
            while True:
                now = self.world.now()
                self.update(now)
                shell.send_everywhere(self.outgoing(now))
                wake = min(self.next_due(), now + UPDATE_PERIOD)
                await asyncio.sleep(max(0.0, wake - self.world.now()))
        finally:
            for transport in transports:
                transport.close()

    def close(self) -> None:
        """Release the socket of a vehicle that is not run (run() closes its own when it ends)."""
        self.socket.close()


class _Datagrams(asyncio.DatagramProtocol):
    """One of the vehicle's sockets: hands datagrams to the vehicle and sends its replies at once, to
    every endpoint of the vehicle (`endpoints`, shared by the main link and its mirrors)."""

    def __init__(self, vehicle: MavlinkVehicle, endpoints: list, *, peer: tuple[str, int] | None = None,
                 answer_last_sender: bool = False):
        self.vehicle = vehicle
        self.endpoints = endpoints
        endpoints.append(self)
        self.peer = peer
        self.transport: asyncio.DatagramTransport | None = None
        self._answer_last_sender = answer_last_sender

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        if self._answer_last_sender:
            self.peer = addr
        now = self.vehicle.world.now()
        self.vehicle.receive(data, now)
        self.send_everywhere(self.vehicle.outgoing(now))

    def error_received(self, exc: Exception) -> None:
        log.debug("socket error: %s", exc)  # e.g. nobody listening on the udpout port yet

    def send_everywhere(self, datagrams: list[bytes]) -> None:
        for endpoint in self.endpoints:
            endpoint.send_all(datagrams)

    def send_all(self, datagrams: list[bytes]) -> None:
        if self.peer is None or self.transport is None:
            return  # udpin before anyone has spoken: nobody to talk to
        for data in datagrams:
            self.transport.sendto(data, self.peer)


def parse_mirror(text: str) -> Address:
    """A mirror endpoint: udpout:HOST:PORT on loopback; ValueError with the reason otherwise."""
    address = parse_address(text)
    if address.kind != "udpout":
        raise ValueError(f"{text!r}: a mirror sends to its peer: udpout:127.0.0.1:PORT")
    return address
