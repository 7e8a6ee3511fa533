"""`follower run --config configs/ardupilot.toml | px4.toml | bebop.toml | sim-bebop.toml` flies a simulated
vehicle of that kind end to end, with video, as the README shows: connect, take off, guided, engage.

The MAVLink configs are used exactly as shipped (their addresses and ports are loopback). The Bebop's
is used with its host moved to loopback and its SDP file replaced by the one the simulated Bebop writes
for its RTP stream to a free local port: its shipped addresses are the real drone's access point, and
tests send nothing beyond this machine. The console is the configs' default, the ipc:// sockets of the
runtime directory (a private one per test, as systemd's RuntimeDirectory would be), which the client
finds as `follower console` does.
"""

from __future__ import annotations

import shutil
import socket
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest

from follower.config import load_config
from follower.daemon.console import ConsoleClient, ConsoleTimeout, find_endpoints
from follower.sim.vehicles.world import TruthClient
from tests.hil.conftest import (FOLLOWER, ROOT, VEHICLE_SETUP, Daemon, Process, Vehicle, free_port, wait_for,
                                write_config)
from tests.hil.test_vehicles import fly_engaged, take_off_and_engage
from tests.sockets import port_is_free

pytestmark = pytest.mark.slow


@pytest.fixture
def runtime_directory(monkeypatch):
    """$RUNTIME_DIRECTORY for the daemon (its child inherits it) and the client: short, for a socket path."""
    folder = Path(tempfile.mkdtemp(prefix="fh-"))
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(folder))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def vehicle_for(config_path, tmp_path, protocol: str, truth: str) -> Process:
    """The simulated vehicle at the address the config expects, its camera at the config's RTSP port (the
    Bebop's: RTP to a free port, described in the SDP file the config names)."""
    config = load_config(config_path)
    if protocol == "bebop":
        listen = f"127.0.0.1:{config.link.discovery_port}"
        camera = ["--camera-port", str(free_port(socket.SOCK_DGRAM)), "--sdp", config.video.url]
        fixed = [(config.link.discovery_port, socket.SOCK_STREAM), (config.link.d2c_port, socket.SOCK_DGRAM)]
    else:
        _, host, port = config.link.address.split(":")
        listen = f"udpout:{host}:{port}"  # the daemon listens (udpin): the vehicle sends to it, as SITL's --out
        camera = ["--camera-port", config.video.url.split(":")[2].split("/")[0]]
        fixed = [(int(camera[1]), socket.SOCK_STREAM), (int(port), socket.SOCK_DGRAM)]
    # The shipped configs' ports are fixed, and any client socket of an earlier test may hold one as its
    # ephemeral port for a while (the Bebop's are replaced by free ones, above).
    for port_number, kind in fixed:
        wait_for(lambda: port_is_free(port_number, kind), 30, f"port {port_number} of configs/{config_path.stem}.toml to be free")
    vehicle = Process(f"vehicle-{protocol}", FOLLOWER + ["sim", "vehicle", "--protocol", protocol, "--listen", listen,
                                                         "--truth", truth, *camera, *VEHICLE_SETUP.get(protocol, ())],
                      tmp_path)
    vehicle.wait_line("ready", timeout=60)
    return vehicle


@pytest.mark.parametrize("name,protocol", [("ardupilot", "ardupilot"), ("px4", "px4"), ("bebop", "bebop"),
                                           ("sim-bebop", "bebop")])
def test_follower_run_with_the_shipped_config_flies_the_simulated_vehicle(name, protocol, tmp_path, runtime_directory):
    """The README's walkthrough: the vehicle, `follower run --config configs/NAME.toml`, then the operator's
    take-off, guided and engage; the vehicle (its truth, not the daemon's account) follows the user."""
    data = tomllib.loads((ROOT / "configs" / f"{name}.toml").read_text())
    data.setdefault("log", {})["dir"] = str(tmp_path / "flights")  # not the checkout's runs/flights
    if protocol == "bebop":
        # The Bebop's own ports (44444, 43210) lie in Linux's ephemeral range, where any process's client
        # socket may hold one for minutes (this test timed out on 44444 so): free ones instead.
        data["link"].update(discovery_port=free_port(), d2c_port=free_port(socket.SOCK_DGRAM))
    if name == "bebop":
        data["link"]["host"] = "127.0.0.1"
        data["video"]["url"] = str(tmp_path / "bebop.sdp")  # written by the simulated Bebop
    path = write_config(tmp_path / f"{name}.toml", data)
    config = load_config(path)
    truth = f"tcp://127.0.0.1:{free_port()}"
    process = vehicle_for(path, tmp_path, protocol, truth)
    daemon_process = Process(f"daemon-{name}", FOLLOWER + ["run", "--config", str(path)], tmp_path)
    try:
        assert config.console.command is None  # the shipped configs leave the console at its default
        command, _ = find_endpoints()
        assert command == f"ipc://{runtime_directory / 'console.sock'}"
        with ConsoleClient(command, timeout=2.0) as console:
            def connected():
                if daemon_process.proc.poll() is not None:
                    pytest.fail(f"the daemon exited with {daemon_process.proc.returncode}:\n{daemon_process.tail()}")
                try:
                    status = console.request({"cmd": "status"})
                except ConsoleTimeout:
                    return None
                link, video = status["link"], status["video"]
                ready = link and link["connection"] == "connected" and link["mode"] and video["connection"] == "connected"
                return link if ready else None
            link = wait_for(connected, 30, f"the daemon with configs/{name}.toml to connect (link and video)")
            assert link["armed"] is False and link["accepts_commands"] is False
            vehicle = Vehicle(protocol, process, TruthClient(truth), {}, {})
            daemon = Daemon(daemon_process, console, path)
            take_off_and_engage(vehicle, daemon)
            errors = [t["errors"]["distance"] for t in fly_engaged(vehicle, daemon, 4.0)]
            assert np.median(errors) < 0.6, f"median distance error {np.median(errors):.2f} m"
    finally:
        daemon_process.stop()
        process.stop()
        print(daemon_process.tail())
