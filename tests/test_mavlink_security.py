"""The MAVLink link under a hostile local process (tests/peers/mavlink_adversary.py, a third process on
loopback) with the simulated PX4: forged odometry, spoofed system ids, first-bind heartbeats,
reply-hijack floods, and, with signing on, unsigned and wrongly signed frames; at least 10,000 frames
of each class. Also: installing a signing key with `follower mavlink setup-signing`."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

from follower.cli import main as cli
from follower.links.mavlink.autopilots import PX4
from follower.links.mavlink.link import MavlinkLink
from follower.links.mavlink.signing import read_key_file, write_key_file
from follower.sim.vehicles.px4 import SimPX4
from tests.sockets import free_port
from tests.test_mavlink_link import LOCALHOST, SimVehicle, _Clock, config, received, until

ADVERSARY = Path(__file__).resolve().parent / "peers" / "mavlink_adversary.py"
PER_CLASS = 10_000
now = time.monotonic


class Adversary:
    """The adversary process; `send` floods one class at the link's port and waits until it is sent."""

    def __init__(self):
        self.process = subprocess.Popen([sys.executable, str(ADVERSARY)], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True)

    def _ask(self, request: dict) -> dict:
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        return json.loads(self.process.stdout.readline())

    async def send(self, kind: str, port: int, count: int = PER_CLASS) -> int:
        answer = await asyncio.to_thread(self._ask, {"cmd": "send", "class": kind, "count": count, "port": port})
        return answer["sent"]

    def report(self) -> dict:
        return self._ask({"cmd": "report"})

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.process.stdin.flush()
            self.process.wait(5.0)


async def take_off_and_offboard(link) -> None:
    await until(lambda: link.health(now()).connection.value == "connected", 3.0, "a HEARTBEAT")
    await until(lambda: link.latest() and link.health(now()).airborne is False, 3.0, "odometry")
    ok, sentence = link.vehicle("takeoff", now())
    assert ok, sentence
    await until(lambda: (link.health(now()).detail["action"] or {}).get("state") == "done", 10.0, "the takeoff")
    ok, sentence = link.vehicle("guided", now())
    assert ok, sentence
    await until(lambda: link.health(now()).accepts_commands, 4.0, "OFFBOARD")


def test_the_adversary_diverts_no_setpoint_and_no_forged_odometry_reaches_one():
    port = free_port(socket.SOCK_DGRAM)
    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{port}", autopilot="px4"), _Clock())
    adversary = Adversary()

    async def main():
        task = asyncio.ensure_future(link.run())
        try:
            # First-bind spoofs before the vehicle speaks: other systems claiming to be armed autopilots.
            assert await adversary.send("first_bind", port) == PER_CLASS
            await asyncio.sleep(0.2)
            h = link.health(now())
            assert h.connection.value == "connecting" and h.detail["transport"]["peer"] is None
            assert h.detail["codec"]["dropped_other_system"] >= 0.9 * PER_CLASS and h.detail["codec"]["frames"] == 0
            with SimVehicle(SimPX4, f"udpout:{LOCALHOST}:{port}") as vehicle:
                await take_off_and_offboard(link)
                assert link.health(now()).detail["transport"]["peer"].startswith(f"{LOCALHOST}:")
                await fly_under_attack(vehicle)
        finally:
            link.close()
            await asyncio.wait_for(task, 2.0)

    async def fly_under_attack(vehicle):
        sent: list[dict] = []
        count = received(vehicle.truth(), "SET_POSITION_TARGET_LOCAL_NED")
        attack = asyncio.ensure_future(flood())
        while not attack.done():  # the daemon's tick, forward at 1 m/s^2
            velocity = link.latest().odometry.velocity_world  # what the link believes, from the vehicle
            setpoint = link.send([1.0, 0.0, 0.0, 0.0], now())
            assert setpoint is not None, link.health(now()).reason
            sent.append({**setpoint, "believed": math.hypot(velocity[0], velocity[1])})
            await asyncio.sleep(1 / 30)
        classes = attack.result()
        assert all(n == PER_CLASS for n in classes.values()), classes
        await asyncio.sleep(0.2)
        h = link.health(now())
        report = adversary.report()
        # Nothing at all reached the adversary's sockets: not a setpoint, not a heartbeat.
        assert (report["received"], report["setpoints"]) == (0, 0), report
        # Its frames never reached the codec: every one was from an address other than the vehicle's.
        assert h.detail["transport"]["spoofed"] >= 0.9 * len(classes) * PER_CLASS, h.detail["transport"]
        assert h.detail["transport"]["peer_moves"] == 0
        # No forged odometry entered: every setpoint came from the vehicle's own, plausible velocity.
        assert h.detail["implausible"] == 0 and h.detail["codec"]["dropped_other_system"] < 1.1 * PER_CLASS
        assert len(sent) > 20
        # The reference leads the vehicle's own velocity by at most REFERENCE_GAIN * velocity_lead_mps (its next
        # sample may be a little faster).
        lead = PX4.REFERENCE_GAIN * link.config.velocity_lead_mps
        for s in sent:
            assert math.hypot(s["vx"], s["vy"]) < s["believed"] + lead + 0.1, s
        truth = vehicle.truth()
        believed = link.latest().odometry.velocity_world
        assert math.dist(believed, truth["velocity"]) < 0.2, (believed, truth["velocity"])
        assert truth["mode"] == "OFFBOARD" and h.accepts_commands
        assert received(truth, "SET_POSITION_TARGET_LOCAL_NED") - count >= 0.8 * len(sent)  # ours reached it
        assert not any("hijack" in text for text in truth["statustext"])

    async def flood() -> dict:
        classes = {}
        for kind in ("forged_odometry", "spoofed_ids", "hijack", "first_bind"):
            classes[kind] = await adversary.send(kind, port)
        return classes

    try:
        asyncio.run(main())
    finally:
        adversary.close()


def test_with_signing_on_no_unsigned_or_forged_frame_changes_anything(tmp_path):
    key_file = write_key_file(tmp_path / "mavlink.key")
    key = read_key_file(key_file)
    port = free_port(socket.SOCK_DGRAM)
    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{port}", autopilot="px4", signing_key=key_file), _Clock())
    adversary = Adversary()

    async def main():
        task = asyncio.ensure_future(link.run())
        try:
            # Before the vehicle speaks: the vehicle's own ids, unsigned and wrongly signed, armed in OFFBOARD,
            # with absurd odometry and a hijack flood. None binds the link or changes what it knows.
            kinds = ("first_bind_as_vehicle", "forged_odometry", "hijack", "bad_signature")
            for kind in kinds:
                assert await adversary.send(kind, port) == PER_CLASS
            await asyncio.sleep(0.2)
            h = link.health(now())
            codec = h.detail["codec"]
            assert h.connection.value == "connecting" and h.mode is None and h.armed is None
            assert link.latest() is None and codec["frames"] == 0 and h.detail["transport"]["peer"] is None
            assert codec["dropped_unsigned"] >= 0.9 * 3 * PER_CLASS, codec
            assert codec["dropped_bad_signature"] >= 0.9 * PER_CLASS, codec
            assert adversary.report()["received"] == 0
            # The vehicle (with the key) binds at once, in spite of the forged far-future timestamps.
            with SimVehicle(SimPX4, f"udpout:{LOCALHOST}:{port}", signing_key=key) as vehicle:
                h = await until(lambda: (h := link.health(now())).connection.value == "connected" and h, 3.0,
                                "the signed vehicle")
                assert h.mode == "LOITER" and h.armed is False  # PX4 boots in Hold
                await until(link.latest, 2.0, "odometry")
                for kind in kinds:
                    await adversary.send(kind, port)
                await asyncio.sleep(0.2)
                truth = vehicle.truth()
                assert truth["signing"] and truth["unsigned"] == 0  # everything we sent it was signed
                assert truth["received"].get("HEARTBEAT", 0) >= 1
                h = link.health(now())
                assert h.connection.value == "connected" and h.mode == "LOITER" and h.armed is False
                assert link.latest().implausible is None and h.detail["implausible"] == 0
                assert adversary.report()["received"] == 0
        finally:
            link.close()
            await asyncio.wait_for(task, 2.0)

    try:
        asyncio.run(main())
    finally:
        adversary.close()


def test_setup_signing_installs_the_key_on_the_vehicle(tmp_path, capsys):
    key_file = tmp_path / "mavlink.key"
    assert cli(["mavlink", "keygen", str(key_file)]) == 0
    assert key_file.stat().st_mode & 0o777 == 0o600
    assert cli(["mavlink", "keygen", str(key_file)]) == 2  # never replaced without --force
    port = free_port(socket.SOCK_DGRAM)
    conf = tmp_path / "px4.toml"
    conf.write_text(f'[link]\nkind = "mavlink"\nautopilot = "px4"\naddress = "udpin:{LOCALHOST}:{port}"\n'
                    f'signing_key = "{key_file}"\n')
    with SimVehicle(SimPX4, f"udpout:{LOCALHOST}:{port}") as vehicle:
        assert not vehicle.truth()["signing"]
        capsys.readouterr()
        assert cli(["mavlink", "setup-signing", "--config", str(conf), "--timeout", "5"]) == 0
        assert "signing key installed on system 1" in capsys.readouterr().out
        assert vehicle.truth()["signing"]

        # The daemon's link with the key hears it; one with another key hears nothing from it.
        async def connects(key_path) -> bool:
            link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{port}", autopilot="px4", signing_key=key_path),
                               _Clock())
            task = asyncio.ensure_future(link.run())
            try:
                await asyncio.sleep(1.5)
                return link.health(now()).connection.value == "connected"
            finally:
                link.close()
                await asyncio.wait_for(task, 2.0)

        other = write_key_file(tmp_path / "other.key")
        assert asyncio.run(connects(key_file)) and not asyncio.run(connects(other))
    conf.write_text(f'[link]\nkind = "mavlink"\naddress = "udpin:{LOCALHOST}:{port}"\n')
    assert cli(["mavlink", "setup-signing", "--config", str(conf)]) == 2  # no key configured
    assert "needs [link] kind" in capsys.readouterr().err
