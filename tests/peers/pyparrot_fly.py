"""Fly a Bebop with pyparrot, the independent ARSDK3 client, and print what it saw as one JSON line.

Run with the pyparrot peer venv: pyparrot_fly.py DISCOVERY_PORT D2C_PORT
Connects to 127.0.0.1, reads the sensors, asks for all states, takes off, flies forward with PCMD
(pitch 50 % for 2 s), hovers, lands and disconnects.

pyparrot finds a Bebop by mDNS (zeroconf) unless it is given an address; with one it connects to TCP
44444 and binds its UDP receive port on 0.0.0.0. Its module's socket factory is replaced so that the
handshake goes to the test's discovery port and every bind stays on loopback.
"""

import json
import socket as _socket
import sys
import types

import pyparrot.networking.wifiConnection as wifi
from pyparrot.Bebop import Bebop

DISCOVERY_PORT, D2C_PORT = int(sys.argv[1]), int(sys.argv[2])


class LoopbackSocket(_socket.socket):
    def connect(self, address):
        host, port = address
        super().connect((host, DISCOVERY_PORT if port == 44444 else port))

    def bind(self, address):
        super().bind(("127.0.0.1", address[1]))


wifi.socket = types.SimpleNamespace(**{**vars(_socket), "socket": LoopbackSocket})

bebop = Bebop(drone_type="Bebop2", ip_address="127.0.0.1")
bebop.drone_connection.udp_receive_port = D2C_PORT
report = {"connected": bebop.connect(3)}
if report["connected"]:
    bebop.ask_for_state_update()
    bebop.smart_sleep(1.0)
    report["sensors_landed"] = dict(bebop.sensors.sensors_dict)
    bebop.safe_takeoff(10)
    report["state_after_takeoff"] = bebop.sensors.flying_state
    bebop.fly_direct(roll=0, pitch=50, yaw=0, vertical_movement=0, duration=2.0)
    report["sensors_flying"] = dict(bebop.sensors.sensors_dict)
    bebop.smart_sleep(1.0)
    bebop.safe_land(10)
    report["state_after_landing"] = bebop.sensors.flying_state
    report["battery"] = bebop.sensors.battery
    bebop.disconnect()
print("RESULT " + json.dumps(report, default=str), flush=True)
