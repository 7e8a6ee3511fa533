"""`follower run --config configs/ardupilot.toml | px4.toml | bebop.toml` connects to a simulated vehicle
of that kind, and the console shows link health, mode and armed state.

The MAVLink configs are used exactly as shipped (their addresses and ports are loopback). The Bebop's
is used with its host moved to loopback and its SDP file replaced by the one the simulated Bebop writes
for its RTP stream to a free local port: its shipped addresses are the real drone's access point, and
tests send nothing beyond this machine.
"""

from __future__ import annotations

import socket
import tomllib

import pytest

from follower.config import load_config
from follower.daemon.console import ConsoleClient, ConsoleTimeout
from tests.hil.conftest import FOLLOWER, ROOT, Process, free_port, wait_for, write_config

pytestmark = pytest.mark.slow


def vehicle_for(config_path, tmp_path, protocol: str) -> Process:
    """The simulated vehicle at the address the config expects, its camera at the config's RTSP port (the
    Bebop's: RTP to a free port, described in the SDP file the config names)."""
    config = load_config(config_path)
    if protocol == "bebop":
        listen = f"127.0.0.1:{config.link.discovery_port}"
        camera = ["--camera-port", str(free_port(socket.SOCK_DGRAM)), "--sdp", config.video.url]
    else:
        _, host, port = config.link.address.split(":")
        listen = f"udpout:{host}:{port}"  # the daemon listens (udpin): the vehicle sends to it, as SITL's --out
        camera = ["--camera-port", config.video.url.split(":")[2].split("/")[0]]
    vehicle = Process(f"vehicle-{protocol}", FOLLOWER + ["sim", "vehicle", "--protocol", protocol, "--listen", listen,
                                                         *camera], tmp_path)
    vehicle.wait_line("ready", timeout=60)
    return vehicle


@pytest.mark.parametrize("protocol", ["ardupilot", "px4", "bebop"])
def test_follower_run_with_the_shipped_config_connects(protocol, tmp_path):
    path = ROOT / "configs" / f"{protocol}.toml"
    if protocol == "bebop":
        data = tomllib.loads(path.read_text())
        data["link"].update(host="127.0.0.1", discovery_port=free_port())
        data["link"]["d2c_port"] = free_port()
        data["video"]["url"] = str(tmp_path / "bebop.sdp")  # written by the simulated Bebop
        path = write_config(tmp_path / "bebop.toml", data)
    config = load_config(path)
    vehicle = vehicle_for(path, tmp_path, protocol)
    daemon = Process(f"daemon-{protocol}", FOLLOWER + ["run", "--config", str(path)], tmp_path)
    try:
        with ConsoleClient(config.console.command, timeout=2.0) as console:
            def connected():
                if daemon.proc.poll() is not None:
                    pytest.fail(f"the daemon exited with {daemon.proc.returncode}:\n{daemon.tail()}")
                try:
                    link = console.request({"cmd": "status"})["link"]
                except ConsoleTimeout:
                    return None
                video = console.request({"cmd": "status"})["video"]
                ready = link and link["connection"] == "connected" and link["mode"] and video["connection"] == "connected"
                return link if ready else None
            link = wait_for(connected, 30, f"the daemon with configs/{protocol}.toml to connect (link and video)")
        assert link["armed"] is False and link["accepts_commands"] is False
    finally:
        daemon.stop()
        vehicle.stop()
        print(daemon.tail())
