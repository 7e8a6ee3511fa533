"""A simulated Parrot Bebop 2 speaking ARSDK3 on loopback: the far end of the Bebop link's tests.

It answers the ARDiscovery JSON handshake on TCP (44444 by default), then exchanges ARNetworkAL
frames over UDP: it receives on its c2d port (54321, or a free one when that is taken; the
handshake announces it) and sends to the controller's d2c port. As the real drone it

- reports FlyingStateChanged on every change, and takes off (motors spin up, climb to about 1 m,
  about 2 s) and lands (about 0.5 m/s) through the states takingoff, hovering, landing, landed;
- reports its settings (max tilt 15 degrees, max rotation speed 100 degrees/s, max vertical speed
  1 m/s; changeable by the settings commands, clamped to the Bebop 2's ranges) on AllSettings, and
  its states on AllStates;
- sends SpeedChanged (NED, from the optical-flow reading), AttitudeChanged and AltitudeChanged at
  about 5 Hz, BatteryStateChanged when the level drops, and pings its controller;
- raises AlertStateChanged low_battery below 20 % and critical_battery below 10 % (none again when
  charged), and at a critical battery acknowledges TakeOff but stays landed;
- flies PCMD: with flag 1, roll and pitch are tilts in percent of max tilt, yaw a rotation speed in
  percent of max rotation speed (positive clockwise), gaz a climb rate in percent of max vertical
  speed; with flag 0 roll and pitch are ignored and it holds its position, and after 0.25 s
  without any PCMD it hovers (it keeps the last command briefly, then stops);
- cuts its motors on Emergency.

A pilot's side channel (`pilot`) presses the remote's buttons: land, takeoff, emergency. Faults for
the tests (`inject`): "alert" {"state": NAME} raises any AlertStateChanged, "battery" {"percent": P}
sets the battery level (and with it the battery alerts).
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
from collections import Counter
from dataclasses import replace

import numpy as np

from follower.core.types import wrap_angle, yaw_to_world
from follower.links.bebop.codec import ArNetwork, CommandReceived
from follower.links.bebop.commands import ALERT_STATES
from follower.links.bebop.discovery import MAX_MESSAGE, HandshakeResponse, parse_request
from follower.core.motion import GRAVITY as G

log = logging.getLogger(__name__)

C2D_PORT = 54321
TICK = 0.02  # s
PCMD_HOLD = 0.25  # s a PCMD stays in effect without a newer one
SPIN_UP = 0.4  # s of motor ramp before the take-off climb
TAKEOFF_ALTITUDE = 1.0  # m
TAKEOFF_CLIMB = 0.7  # m/s
LANDING_SPEED = 0.5  # m/s
HOVER_TAU = 0.5  # s: position hold brakes the velocity with this time constant
ALTITUDE_TAU = 0.5  # s: altitude hold (gaz 0) closes the height error with this time constant
EMERGENCY_SETTLE = 1.0  # s on the floor after a cut before it reports landed
PING_PERIOD = 1.0  # s
BATTERY_DRAIN = 4.0 / 60.0  # % per second with the motors on (about 25 minutes of flight)
HANDSHAKE_TIMEOUT = 2.0  # s for the controller's JSON
LOW_BATTERY, CRITICAL_BATTERY = 20, 10  # %: the battery alerts below these

# Bebop 2 settings: (default, min, max), as the drone reports them in its *Changed events.
MAX_TILT = (15.0, 5.0, 30.0)  # degrees
MAX_ROTATION_SPEED = (100.0, 10.0, 200.0)  # degrees/s
MAX_VERTICAL_SPEED = (1.0, 0.5, 2.5)  # m/s
_SETTINGS = {
    "ardrone3.PilotingSettings.MaxTilt": ("max_tilt", MAX_TILT, "ardrone3.PilotingSettingsState.MaxTiltChanged"),
    "ardrone3.SpeedSettings.MaxRotationSpeed": ("max_rotation_speed", MAX_ROTATION_SPEED,
                                                "ardrone3.SpeedSettingsState.MaxRotationSpeedChanged"),
    "ardrone3.SpeedSettings.MaxVerticalSpeed": ("max_vertical_speed", MAX_VERTICAL_SPEED,
                                                "ardrone3.SpeedSettingsState.MaxVerticalSpeedChanged"),
}
FLYING_STATE_VALUES = {"landed": 0, "takingoff": 1, "hovering": 2, "flying": 3, "landing": 4, "emergency": 5}


def _address(listen: str) -> tuple[str, int]:
    host, _, port = listen.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--listen {listen!r}: expected HOST:PORT with a port number below 65536")
    return host, int(port)


class SimBebop:
    """The protocol class for `follower sim vehicle --protocol bebop`: Cls(world, listen, **options).
    Its sockets are bound on construction, so a bad address fails at once."""

    def __init__(self, world, listen: str = "127.0.0.1:44444", *, c2d_port: int | None = None,
                 stream_port: int | None = None):
        self.world = world
        # Where this simulation's camera streams its RTP (--camera-port; None: no camera). The real drone
        # streams to the port the controller asks for in the handshake; a controller that asks for
        # another port is told so in the log and counted, since its video would never arrive.
        self.stream_port = stream_port
        self._requested_stream_port: int | None = None
        self._stream_port_mismatches = 0
        host, port = _address(listen)
        self._tcp = socket.create_server((host, port))
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.setblocking(False)
        try:
            try:
                self._udp.bind((host, C2D_PORT if c2d_port is None else c2d_port))
            except OSError:
                if c2d_port is not None:
                    raise
                self._udp.bind((host, 0))  # 54321 is taken: any port, the handshake tells the controller
        except OSError:
            self._tcp.close()
            self._udp.close()
            raise
        self.c2d_port = self._udp.getsockname()[1]
        self.discovery_port = self._tcp.getsockname()[1]
        self.flying_state = "hovering" if world.motors else "landed"
        self.max_tilt = MAX_TILT[0]  # degrees
        self.max_rotation_speed = MAX_ROTATION_SPEED[0]  # degrees/s
        self.max_vertical_speed = MAX_VERTICAL_SPEED[0]  # m/s
        self._apply_limits()
        self.video_enabled = False
        self.battery = 100.0
        self._battery_sent = 100
        self.alert = "none"
        self._codec_counters: Counter[str] = Counter()
        self._net: ArNetwork | None = None
        self._controller: tuple[str, int] | None = None
        self._controller_name = ""
        self._handshakes = 0
        self._received: Counter[str] = Counter()
        self._foreign = 0
        self._pcmd: dict | None = None
        self._pcmd_time: float | None = None
        self._pcmd_flag0 = 0
        self._state_since = world.now()
        self._z_hold = float(world.flight.drone.state.position[2])
        self._last_odometry_time = -math.inf
        self._last_ping = -math.inf

    # -- the protocol-class contract ------------------------------------------------------------

    async def run(self) -> None:
        server = await asyncio.start_server(self._handshake, sock=self._tcp)
        tasks = [asyncio.ensure_future(self._receive()), asyncio.ensure_future(self._tick())]
        try:
            await asyncio.gather(*tasks)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            server.close()
            self._udp.close()

    def truth_extra(self) -> dict:
        pcmd = self._pcmd
        return {"bebop": {
            "flying_state": self.flying_state,
            "settings": {"max_tilt_deg": self.max_tilt, "max_rotation_speed_dps": self.max_rotation_speed,
                         "max_vertical_speed": self.max_vertical_speed},
            "pcmd_count": self._received["ardrone3.Piloting.PCMD"],
            "pcmd_flag0_count": self._pcmd_flag0,
            "last_pcmd": dict(pcmd) if pcmd else None,
            "last_pcmd_time": self._pcmd_time,
            "commands": dict(self._received),
            "malformed_dropped": self._codec_counters["malformed_frames"] + self._codec_counters["malformed_commands"],
            "codec": dict(self._codec_counters),
            "foreign_datagrams": self._foreign,
            "controller": None if self._controller is None else f"{self._controller[0]}:{self._controller[1]}",
            "controller_name": self._controller_name,
            "handshakes": self._handshakes,
            "c2d_port": self.c2d_port,
            "stream_port": self.stream_port,
            "requested_stream_port": self._requested_stream_port,
            "stream_port_mismatches": self._stream_port_mismatches,
            "video_enabled": self.video_enabled,
            "battery_percent": int(self.battery),
            "alert": self.alert,
        }}

    def inject(self, fault: str, request: dict) -> tuple[bool, str]:
        """The side channel's faults: "alert" {"state": NAME}, "battery" {"percent": 0..100}."""
        if fault == "alert":
            state = request.get("state")
            if state not in ALERT_STATES:
                return False, f"state must be one of {', '.join(ALERT_STATES)}, got {state!r}"
            self._set_alert(state)
            return True, f"alert {state}"
        if fault == "battery":
            percent = request.get("percent")
            if isinstance(percent, bool) or not isinstance(percent, (int, float)) or not 0 <= percent <= 100:
                return False, f"percent must be a number in [0, 100], got {percent!r}"
            self.battery = float(percent)
            return True, f"battery at {percent:g} %"
        return False, f"unknown vehicle fault {fault!r}; one of alert, battery"

    def pilot(self, mode: str) -> tuple[bool, str]:
        """The remote's buttons: "land", "takeoff", "emergency"."""
        if mode == "land":
            if self.flying_state in ("takingoff", "hovering", "flying"):
                self._set_state("landing")
                return True, "landing button: the Bebop lands"
            return False, f"nothing to land: the Bebop is {self.flying_state}"
        if mode == "takeoff":
            if self._take_off():
                return True, "take-off button: the Bebop takes off"
            if self.flying_state == "landed":
                return False, f"critical battery ({self.battery:.0f} %): the Bebop does not take off"
            return False, f"the Bebop takes off only when landed; it is {self.flying_state}"
        if mode == "emergency":
            self._cut_motors()
            return True, "emergency: motors cut"
        return False, f"unknown pilot action {mode!r}: a Bebop's remote has land, takeoff, emergency"

    # -- handshake (TCP) ------------------------------------------------------------------------

    async def _handshake(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")[0]
        data = b""
        try:
            async with asyncio.timeout(HANDSHAKE_TIMEOUT):
                while len(data) < MAX_MESSAGE:  # the controller sends one JSON object and waits
                    chunk = await reader.read(MAX_MESSAGE)
                    if not chunk:
                        break
                    data += chunk
                    try:
                        request = parse_request(data)
                        break
                    except ValueError:
                        continue
            request = parse_request(data)
        except (TimeoutError, ValueError, OSError) as exc:
            log.warning("handshake from %s refused: %s", peer, exc or "timeout")
            writer.write(HandshakeResponse(status=-1, c2d_port=self.c2d_port).encode())
        else:
            # One controller at a time; a new one replaces the old (a killed app never says goodbye).
            self._controller = (peer, request.d2c_port)
            self._controller_name = request.controller_name
            self._requested_stream_port = request.stream_port
            if self.stream_port is not None and request.stream_port not in (None, self.stream_port):
                self._stream_port_mismatches += 1
                log.warning("the controller asked for its video on UDP %d; this simulated Bebop streams to "
                            "--camera-port %d", request.stream_port, self.stream_port)
            self._net = ArNetwork("device", self._codec_counters)
            self._handshakes += 1
            writer.write(HandshakeResponse(status=0, c2d_port=self.c2d_port, server_stream_port=5004,
                                           server_control_port=5005, fragment_size=65000,
                                           extra={"c2d_update_port": 51, "c2d_user_port": 21, "qos_mode": 0}).encode())
        try:
            await writer.drain()
        finally:
            writer.close()

    # -- UDP ------------------------------------------------------------------------------------

    async def _receive(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                data, source = await loop.sock_recvfrom(self._udp, 65535)
            except ConnectionError as exc:  # an ICMP error surfacing on the socket: the next datagram is fine
                log.debug("receive: %s", exc)
                continue
            if self._net is None or source[0] != self._controller[0]:
                self._foreign += 1
                continue
            for event in self._net.feed(data, self.world.now()):
                if isinstance(event, CommandReceived):
                    self._on_command(event.command.name, event.command.args)
            self._flush()

    def _send(self, name: str, **args) -> None:
        if self._net is not None:
            self._net.send(name, self.world.now(), **args)

    def _flush(self) -> None:
        if self._net is None:
            return
        for datagram in self._net.datagrams_to_send():
            try:
                self._udp.sendto(datagram, self._controller)
            except OSError as exc:  # the controller's port is gone: its next handshake fixes it
                self._codec_counters["send_errors"] += 1
                log.debug("send to %s failed: %s", self._controller, exc)

    def _on_command(self, name: str, args: dict) -> None:
        self._received[name] += 1
        if name == "ardrone3.Piloting.PCMD":
            self._pcmd, self._pcmd_time = dict(args), self.world.now()
            self.world.received(name, dict(args))
            self._pcmd_flag0 += args["flag"] == 0
        elif name == "ardrone3.Piloting.TakeOff":
            self._take_off()
        elif name == "ardrone3.Piloting.Landing":
            if self.flying_state in ("takingoff", "hovering", "flying"):
                self._set_state("landing")
        elif name == "ardrone3.Piloting.Emergency":
            self._cut_motors()
        elif name in _SETTINGS:
            attribute, (_, low, high), _ = _SETTINGS[name]
            value = args["current"]
            if math.isfinite(value):
                setattr(self, attribute, min(max(value, low), high))
                self._apply_limits()
            self._send_setting(name)
        elif name == "common.Settings.AllSettings":
            for setting in _SETTINGS:
                self._send_setting(setting)
            self._send("common.SettingsState.AllSettingsChanged")
        elif name == "common.Common.AllStates":
            self._send("ardrone3.PilotingState.FlyingStateChanged", state=FLYING_STATE_VALUES[self.flying_state])
            self._send("common.CommonState.BatteryStateChanged", battery_percent=int(self.battery))
            self._send("ardrone3.PilotingState.AlertStateChanged", state=ALERT_STATES.index(self.alert))
            self._send_video_state()
            self._send("common.CommonState.AllStatesChanged")
        elif name == "ardrone3.MediaStreaming.VideoEnable":
            self.video_enabled = bool(args["enable"])
            self._send_video_state()

    def _send_setting(self, command: str) -> None:
        attribute, (_, low, high), event = _SETTINGS[command]
        self._send(event, current=getattr(self, attribute), min=low, max=high)

    def _send_video_state(self) -> None:
        self._send("ardrone3.MediaStreamingState.VideoEnableChanged", enabled=0 if self.video_enabled else 1)

    def _apply_limits(self) -> None:
        """The autopilot's limits are the settings: the drone model clips to them."""
        drone = self.world.flight.drone
        drone.p = replace(drone.p, max_tilt=math.radians(self.max_tilt), wz_max=math.radians(self.max_rotation_speed),
                          vz_max=self.max_vertical_speed)

    # -- flight ---------------------------------------------------------------------------------

    def _set_state(self, state: str) -> None:
        if state != self.flying_state:
            self.flying_state = state
            self._state_since = self.world.now()
            self._send("ardrone3.PilotingState.FlyingStateChanged", state=FLYING_STATE_VALUES[state])
            self._flush()

    def _set_alert(self, alert: str) -> None:
        if alert != self.alert:
            self.alert = alert
            self._send("ardrone3.PilotingState.AlertStateChanged", state=ALERT_STATES.index(alert))
            self._flush()

    def _take_off(self) -> bool:
        if self.flying_state != "landed" or self.battery < CRITICAL_BATTERY:
            return False
        self.world.motors = True
        self._set_state("takingoff")
        return True

    def _cut_motors(self) -> None:
        self.world.motors = False
        self._set_state("emergency")

    def _active_pcmd(self, now: float) -> dict | None:
        if self._pcmd is None or now - self._pcmd_time > PCMD_HOLD:
            return None
        return self._pcmd

    def _hold_position(self) -> np.ndarray:
        """(ax, ay) braking the horizontal velocity, as the Bebop's hover holds its position."""
        limit = G * math.tan(math.radians(self.max_tilt))
        return np.clip(-self.world.flight.drone.velocity_yaw() / HOVER_TAU, -limit, limit)

    def _pcmd_target(self, pcmd: dict) -> tuple[np.ndarray, bool]:
        """The autopilot-level target (ax, ay, vz, wz) of a PCMD, and whether it moves the drone."""
        tilt = math.radians(self.max_tilt)
        if pcmd["flag"]:
            ax = G * math.tan(pcmd["pitch"] / 100.0 * tilt)  # pitch > 0: nose down, forward
            ay = -G * math.tan(pcmd["roll"] / 100.0 * tilt)  # roll > 0: right, our -y
        else:
            ax, ay = self._hold_position()
        wz = -pcmd["yaw"] / 100.0 * math.radians(self.max_rotation_speed)  # yaw > 0: clockwise
        vz = pcmd["gaz"] / 100.0 * self.max_vertical_speed
        moving = bool(pcmd["flag"] and (pcmd["roll"] or pcmd["pitch"])) or bool(pcmd["yaw"] or pcmd["gaz"])
        return np.array([ax, ay, vz, wz]), moving

    def _climb_to(self, z_target: float, limit: float) -> float:
        """The climb rate of the altitude hold towards z_target."""
        z = float(self.world.flight.drone.state.position[2])
        return float(np.clip((z_target - z) / ALTITUDE_TAU, -limit, limit))

    def _fly(self, now: float) -> None:
        world, state = self.world, self.flying_state
        z = float(world.flight.drone.state.position[2])
        hold = np.array([*self._hold_position(), 0.0, 0.0])
        pcmd = self._active_pcmd(now)
        if state == "takingoff":
            if now - self._state_since >= SPIN_UP:
                hold[2] = max(self._climb_to(TAKEOFF_ALTITUDE, min(TAKEOFF_CLIMB, self.max_vertical_speed)), 0.1)
            world.command(hold)
            if z >= TAKEOFF_ALTITUDE - 0.05:
                self._z_hold = TAKEOFF_ALTITUDE
                self._set_state("hovering")
        elif state == "landing":
            if pcmd is not None and pcmd["gaz"] > 0:  # positive gaz cancels a landing (ardrone3.xml)
                self._z_hold = z
                self._set_state("hovering")
                return
            hold[2] = -LANDING_SPEED
            world.command(hold)
            if world.on_ground:
                world.motors = False
                world.command(np.zeros(4))
                self._set_state("landed")
        elif state in ("hovering", "flying"):
            target, moving = self._pcmd_target(pcmd) if pcmd is not None else (hold, False)
            if target[2] == 0.0:  # gaz 0 holds the altitude
                target[2] = self._climb_to(self._z_hold, self.max_vertical_speed)
            else:
                self._z_hold = z
            world.command(target)
            self._set_state("flying" if moving else "hovering")
        elif state == "emergency" and world.on_ground and now - self._state_since >= EMERGENCY_SETTLE:
            self._set_state("landed")

    async def _tick(self) -> None:
        while True:
            now = self.world.now()
            self.world.step_to(now)
            self._fly(now)
            if self.world.motors:
                self.battery = max(0.0, self.battery - BATTERY_DRAIN * TICK)
            if self._net is not None:
                self._report(now)
                self._net.handle_timer(now)
                self._flush()
            await asyncio.sleep(TICK)

    def _report(self, now: float) -> None:
        drone = self.world.flight.drone
        if drone.odometry_time != self._last_odometry_time:  # a new optical-flow reading, about 5 Hz
            self._last_odometry_time = drone.odometry_time
            s = drone.state
            east, north = yaw_to_world(drone.odometry(), s.yaw)
            self._send("ardrone3.PilotingState.AttitudeChanged", roll=-float(s.tilt[1]), pitch=-float(s.tilt[0]),
                       yaw=float(wrap_angle(math.pi / 2.0 - s.yaw)))
            self._send("ardrone3.PilotingState.AltitudeChanged", altitude=float(s.position[2]))
            self._send("ardrone3.PilotingState.SpeedChanged", speedX=float(north), speedY=float(east),
                       speedZ=-float(s.velocity[2]))
        if int(self.battery) != self._battery_sent:
            self._battery_sent = int(self.battery)
            self._send("common.CommonState.BatteryStateChanged", battery_percent=self._battery_sent)
            if self.battery < CRITICAL_BATTERY:
                self._set_alert("critical_battery")
            elif self.battery < LOW_BATTERY:
                self._set_alert("low_battery")
            elif self.alert in ("low_battery", "critical_battery"):
                self._set_alert("none")
        if now - self._last_ping >= PING_PERIOD:
            self._last_ping = now
            self._net.ping(now)
