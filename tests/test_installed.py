"""The package as a ground station gets it: the wheel built, installed into a fresh virtual environment,
and from an empty folder `follower demo`, `follower station install`, `follower sim vehicle` with its
camera, and `follower run` with the installed example config against it, watched with `follower console
status`. Nothing of the checkout is visible to those commands (no PYTHONPATH, another folder).

The environment is made without pip and without the system site-packages; the wheel goes in with
--no-deps, and the dependencies (the `sim` extra's too, for the demo) are those of the interpreter
running the tests, made visible by a .pth file, so nothing is downloaded.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import pytest

from follower.daemon.console import ConsoleClient, ConsoleTimeout
from follower.daemon.flightlog import FlightReader
from tests.sockets import free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PYTHON = Path("/usr/bin/python3")
# What the build must not see (a stale build/ would put deleted modules in the wheel).
NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", ".peers", "build", "dist", "*.egg-info", "data", "runs", "out",
                                    "__pycache__", ".pytest_cache", ".hypothesis", "logs")


def _camera_missing() -> str | None:
    if not SYSTEM_PYTHON.exists():
        return f"the simulated camera needs {SYSTEM_PYTHON} with python3-gi (scripts/system-deps.sh)"
    probe = subprocess.run([str(SYSTEM_PYTHON), "-c", "import gi; gi.require_version('GstRtspServer', '1.0')"],
                           capture_output=True)
    return "GStreamer's RTSP server is missing (scripts/system-deps.sh)" if probe.returncode else None


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    """(the installed `follower`, its environment, the wheel)."""
    top = tmp_path_factory.mktemp("installed")
    source, wheels, venv = top / "source", top / "wheels", top / "venv"
    # Without PYTHONPATH: the checkout on it would be "follower, already installed" to pip, and imported.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    shutil.copytree(ROOT, source, symlinks=True, ignore=NOT_SOURCE)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(source),
                    "-w", str(wheels)], check=True, capture_output=True, cwd=top, env=env)
    (wheel,) = wheels.glob("follower-*.whl")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, env=env)
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q",
                    str(wheel)], check=True, capture_output=True, env=env)
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True, env=env).stdout.strip()
    # The test interpreter's packages after the venv's own: the venv's follower (the wheel's) comes first.
    Path(site, "shared-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env.update(PYTHONUNBUFFERED="1", XDG_CONFIG_HOME=str(top / "no-user-config"), PATH=f"{venv / 'bin'}:{env['PATH']}")
    return venv / "bin" / "follower", env, wheel


def test_the_wheel_carries_the_station_files_and_pulls_no_torch_nor_mujoco(station):
    _, _, wheel = station
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        metadata = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    for name in ("policies/a1/policy.toml", "policies/a2/m2.onnx", "policies/a3/m3.onnx", "configs/ardupilot.toml",
                 "configs/bebop.sdp", "systemd/follower.service", "docs/operations.md"):
        assert f"follower/shipped/{name}" in names, name
    assert "follower/sim/vehicles/camera_sender.py" in names
    required = [line.split(":", 1)[1].strip() for line in metadata.splitlines() if line.startswith("Requires-Dist:")]
    base = [r for r in required if "extra ==" not in r]
    assert base and not [r for r in base if re.match(r"(torch|mujoco)\b", r)], base
    assert any(r.startswith("mujoco") and 'extra == "sim"' in r for r in required)
    assert re.search(r"^License-Expression: MIT$", metadata, re.M), "the licence as an SPDX expression"


def _run(station, cwd: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    follower, env, _ = station
    return subprocess.run([str(follower), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_from_an_empty_folder_demo_vehicle_and_daemon(station, tmp_path):
    follower, env, _ = station
    empty = tmp_path / "empty"
    empty.mkdir()
    t0 = time.monotonic()
    where = subprocess.run([str(follower.parent / "python"), "-c", "import follower; print(follower.__file__)"],
                           cwd=empty, env=env, capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(follower.parents[1])), f"the installed package, not the checkout's: {where}"
    assert _run(station, empty, "--version").stdout.strip() == "follower 0.1.0"

    demo = _run(station, empty, "demo", "--duration", "6", "--no-video", timeout=120)
    assert demo.returncode == 0, demo.stderr
    assert (empty / "runs" / "demo" / "summary.json").is_file() and "a3" in demo.stdout
    t_demo = time.monotonic() - t0

    missing = _camera_missing()
    if missing:
        pytest.skip(missing)
    root = tmp_path / "root"
    root.mkdir()
    install = _run(station, empty, "station", "install", "--root", str(root), "--vehicle", "ardupilot")
    assert install.returncode == 0, install.stderr
    config = root / "etc" / "follower" / "follower.toml"
    # The installed example config with what an operator edits: the addresses (free ports here, as
    # the shipped ones may be held by other tests) and the log folder (not /var/log on a test machine).
    mavlink, camera, command, status = free_port(socket.SOCK_DGRAM), free_port(), free_port(), free_port()
    text = config.read_text()
    assert "udpin:127.0.0.1:14550" in text and "rtsp://127.0.0.1:8554/front" in text
    text = (text.replace("udpin:127.0.0.1:14550", f"udpin:127.0.0.1:{mavlink}")
                .replace("rtsp://127.0.0.1:8554/front", f"rtsp://127.0.0.1:{camera}/front")
                .replace("/var/log/follower/flights", str(tmp_path / "flights")))
    text += (f'\n[console]\nunauthenticated_loopback = true\ncommand = "tcp://127.0.0.1:{command}"\n'
             f'status = "tcp://127.0.0.1:{status}"\n')
    config.write_text(text)
    check = _run(station, empty, "config", "check", str(config))
    assert check.returncode == 0 and check.stdout.strip() == f"{config}: ok", check.stderr

    logs = tmp_path / "logs"
    logs.mkdir()
    vehicle = _Started(station, empty, logs / "vehicle.log", "sim", "vehicle", "--protocol", "ardupilot",
                       "--listen", f"udpout:127.0.0.1:{mavlink}", "--camera-port", str(camera))
    daemon = None
    try:
        said = vehicle.wait_for_line("ready", 60)
        assert said == "ready"
        where = vehicle.wait_for_line("sim vehicle", 5)  # where it listens and streams
        assert where == (f"sim vehicle ardupilot: MAVLink udpout:127.0.0.1:{mavlink}, "
                         f"camera rtsp://127.0.0.1:{camera}/front")
        daemon = _Started(station, empty, logs / "daemon.log", "run", "--config", str(config))
        with ConsoleClient(f"tcp://127.0.0.1:{command}", timeout=1.0) as console:
            def connected():
                daemon.check_alive()
                try:
                    s = console.request({"cmd": "status"})
                except ConsoleTimeout:
                    return False
                return s["link"] and s["link"]["connection"] == "connected" and s["video"]["connection"] == "connected"
            _wait(connected, 40, "the installed daemon to connect to the vehicle and its camera", daemon, vehicle)
        shown = _run(station, empty, "console", "status", "--config", str(config))
        assert shown.returncode == 0, shown.stderr
        print(shown.stdout)
        rows = {line.split(None, 1)[0]: line.split(None, 1)[1] for line in shown.stdout.splitlines() if line[:1] != " "}
        assert rows["state"].startswith("PASSIVE") and rows["policy"].startswith("a2 of a1, a2, a3")
        assert rows["link"].startswith("connected") and rows["video"].startswith("connected")
        assert daemon.stop() == 0, daemon.tail()
        daemon = None
    finally:
        if daemon is not None:
            daemon.stop()
        vehicle.stop()
    print(f"demo {t_demo:.1f} s, all {time.monotonic() - t0:.1f} s")
    (log,) = (tmp_path / "flights").glob("flight-*.mcap")
    reader = FlightReader(log)
    assert any(topic == "/tick" for topic, _, _ in list(reader)) and reader.complete  # SIGTERM: closed whole
    meta = reader.metadata
    assert meta["follower"]["version"] == "0.1.0" and "git_commit" not in meta["follower"]  # no checkout here
    assert meta["config"]["path"] == str(config) and meta["vehicle"]["autopilot"] == "ardupilot"
    assert len(meta["policies"]["a2.manifest_sha256"]) == 64


class _Started:
    """A command of the installed package running in the background, its output in a file."""

    def __init__(self, station, cwd: Path, log: Path, *args: str):
        follower, env, _ = station
        self.log = log
        self._out = open(log, "wb")
        self.proc = subprocess.Popen([str(follower), *args], cwd=cwd, env=env, stdout=self._out, stderr=subprocess.STDOUT)

    def tail(self) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-30:])

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            pytest.fail(f"{self.log.stem} exited with {self.proc.returncode}:\n{self.tail()}")

    def wait_for_line(self, text: str, timeout: float) -> str:
        def seen():
            self.check_alive()
            return next((l for l in self.log.read_text(errors="replace").splitlines() if l.startswith(text)), None)
        return _wait(seen, timeout, f"{self.log.stem} to say {text!r}", self)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self._out.close()
        return self.proc.returncode


def _wait(predicate, timeout: float, what: str, *processes: _Started):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    tails = "\n".join(f"--- {p.log.stem}:\n{p.tail()}" for p in processes)
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}\n{tails}")
