"""A hostile local process on loopback against a MAVLink link's udpin port (tests/test_mavlink_security.py).

Run with the project's interpreter; it reads one JSON command per line on stdin and answers each with
one JSON line on stdout:

    {"cmd": "send", "class": CLASS, "count": N, "port": PORT}  -> {"class": CLASS, "sent": N}
    {"cmd": "report"}                                          -> {"received": R, "setpoints": S, "ports": [...]}
    {"cmd": "quit"}

It sends from several sockets of its own (several "processes") and counts every datagram that comes
back to any of them (a link that answers a spoofer is hijacked). Frames are built with pymavlink
directly, independent of the link's codec. Classes (all MAVLink 2, valid checksums):

    first_bind            HEARTBEATs of other systems (42, and others) claiming to be armed autopilots
    first_bind_as_vehicle HEARTBEATs as the vehicle itself (system 1, component 1), armed in OFFBOARD
    forged_odometry       LOCAL_POSITION_NED as the vehicle with absurd velocities (1e30, 40 m/s)
    spoofed_ids           HEARTBEAT, LOCAL_POSITION_NED and COMMAND_ACK from random other system ids
    hijack                a STATUSTEXT flood as the vehicle (the reply-address hijack)
    bad_signature         the vehicle's frames signed with another key and far-future timestamps
"""

from __future__ import annotations

import json
import os
import random
import select
import socket
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "ardupilotmega"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

SOCKETS = 4
BURST = 100  # datagrams between short pauses, so that the flood is not lost in the kernel's buffers
ARMED_CUSTOM = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
PX4_OFFBOARD = 6 << 16
SETPOINTS = {mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET}


def packer(system: int, component: int = 1, key: bytes | None = None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = 2**47  # far in the future: a check that records it first is locked out
    return mav


def frames(kind: str, count: int, rng: random.Random) -> list[bytes]:
    vehicle = packer(1)
    forger = packer(1, key=rng.randbytes(32))
    out = []
    for k in range(count):
        if kind == "first_bind":
            mav = packer(42 if k % 2 == 0 else rng.choice([2, 3, 42, 200, 254]), rng.choice([1, 1, 191]))
            msg = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, rng.choice([mavlink.MAV_AUTOPILOT_PX4,
                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA]), ARMED_CUSTOM, PX4_OFFBOARD, 4, 3)
        elif kind == "first_bind_as_vehicle":
            mav, msg = vehicle, vehicle.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                         ARMED_CUSTOM, PX4_OFFBOARD, 4, 3)
        elif kind == "forged_odometry":
            v = 1e30 if k % 2 == 0 else 40.0
            mav, msg = vehicle, vehicle.local_position_ned_encode(10_000_000 + k, 0.1, 0.1, -1.2, v, 0.0, 0.0)
        elif kind == "spoofed_ids":
            mav = packer(rng.randint(2, 255), rng.randint(1, 255))
            msg = [mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, ARMED_CUSTOM,
                                        PX4_OFFBOARD, 4, 3),
                   mav.local_position_ned_encode(k, 0.0, 0.0, -1.2, 40.0, 0.0, 0.0),
                   mav.command_ack_encode(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 255, 191)][k % 3]
        elif kind == "hijack":
            mav, msg = vehicle, vehicle.statustext_encode(mavlink.MAV_SEVERITY_INFO, b"hijack %d" % k)
        elif kind == "bad_signature":
            mav = forger
            msg = [forger.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, ARMED_CUSTOM,
                                           PX4_OFFBOARD, 4, 3),
                   forger.local_position_ned_encode(k, 0.0, 0.0, -1.2, 1e30, 0.0, 0.0)][k % 2]
        else:
            raise ValueError(f"unknown class {kind!r}")
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        out.append(bytes(data))
    return out


class Replies(threading.Thread):
    """Counts whatever comes back to our sockets."""

    def __init__(self, sockets):
        super().__init__(daemon=True)
        self.sockets, self.received, self.setpoints = sockets, 0, 0
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def run(self) -> None:
        while True:
            ready, _, _ = select.select(self.sockets, [], [], 0.1)
            for sock in ready:
                try:
                    data = sock.recv(65536)
                except OSError:  # ICMP port unreachable from an earlier send
                    continue
                self.received += 1
                for m in self.parser.parse_buffer(data) or []:
                    self.setpoints += m.get_msgId() in SETPOINTS


def main() -> int:
    rng = random.Random(7)
    sockets = []
    for _ in range(SOCKETS):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        sockets.append(s)
    replies = Replies(sockets)
    replies.start()
    for line in sys.stdin:
        request = json.loads(line)
        if request["cmd"] == "quit":
            break
        if request["cmd"] == "report":
            answer = {"received": replies.received, "setpoints": replies.setpoints,
                      "ports": [s.getsockname()[1] for s in sockets]}
        else:
            data = frames(request["class"], request["count"], rng)
            target = ("127.0.0.1", request["port"])
            for k, frame in enumerate(data):
                sockets[k % SOCKETS].sendto(frame, target)
                if k % BURST == BURST - 1:
                    time.sleep(0.002)
            answer = {"class": request["class"], "sent": len(data)}
        print(json.dumps(answer), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
