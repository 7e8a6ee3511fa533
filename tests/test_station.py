"""A ground station from the installed package: what the package carries, where a config's paths and
the config itself are found, `follower config check` (everything the daemon needs at start), `follower
station install --root`, and the operator's `console status` / `watch`."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from follower.cli import build_parser, main
from follower.config import config_search_path, find_config, load_config, parse_config
from follower.shipped import CONFIGS, OPERATIONS, POLICIES, SYSTEMD_UNIT
from tests.sockets import free_port
from tests.test_console import Served

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


# -- what the package carries -------------------------------------------------------------------------


def test_the_package_data_is_the_repository_folders():
    assert POLICIES.resolve() == (ROOT / "policies").resolve()
    assert CONFIGS.resolve() == (ROOT / "configs").resolve()
    assert SYSTEMD_UNIT.resolve() == (ROOT / "systemd" / "follower.service").resolve()
    globs = PYPROJECT["tool"]["setuptools"]["package-data"]["follower.shipped"]
    here = Path(sys.modules["follower.shipped"].__file__).parent
    carried = {p for g in globs for p in here.glob(g)}
    for name in ("a1", "a2", "a3"):
        manifest = tomllib.loads((POLICIES / name / "policy.toml").read_text())
        files = {POLICIES / name / "policy.toml"} | {POLICIES / name / m["file"] for m in manifest["models"].values()}
        assert files <= carried, f"policy {name}: {sorted(map(str, files - carried))} not in the wheel"
    assert {CONFIGS / "bebop.sdp", CONFIGS / "sim.toml", CONFIGS / "ardupilot.toml", SYSTEMD_UNIT, OPERATIONS} <= carried


def test_the_camera_sender_is_part_of_the_package():
    from follower.sim.vehicles import camera

    assert camera.SERVER.is_file() and camera.SERVER.parent == Path(camera.__file__).resolve().parent


def test_a_base_install_pulls_no_torch_and_no_mujoco():
    base = " ".join(PYPROJECT["project"]["dependencies"]).lower()
    assert "torch" not in base and "mujoco" not in base
    assert any("mujoco" in d for d in PYPROJECT["project"]["optional-dependencies"]["sim"])


# -- paths in a config, and where the config is ----------------------------------------------------------


def test_relative_paths_in_a_config_are_relative_to_its_file(tmp_path, monkeypatch):
    folder = tmp_path / "etc"
    folder.mkdir()
    config = folder / "f.toml"
    config.write_text('[video]\nkind = "sdp"\nurl = "cam.sdp"\n'
                      '[link]\nkind = "bebop"\nhost = "127.0.0.1"\nsdp_path = "out/written.sdp"\n'
                      '[policies]\ndir = "pol"\n[log]\ndir = "/abs/flights"\n'
                      '[console]\ncurve_secret_key = "keys/server.key_secret"\ncurve_authorized_keys = "keys/authorized"\n')
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    c = load_config(config)
    assert Path(c.video.url) == folder / "cam.sdp"
    assert c.link.sdp_path == folder / "out" / "written.sdp"
    assert c.policies.dir == folder / "pol"
    assert c.log.dir == Path("/abs/flights")  # absolute: unchanged
    assert c.console.curve_secret_key == folder / "keys" / "server.key_secret"
    assert c.console.curve_authorized_keys == folder / "keys" / "authorized"
    rtsp = folder / "r.toml"
    rtsp.write_text('[video]\nkind = "rtsp"\nurl = "rtsp://127.0.0.1:8554/front"\n')
    assert load_config(rtsp).video.url == "rtsp://127.0.0.1:8554/front"


def test_a_config_without_a_policy_folder_flies_the_installed_policies():
    assert parse_config({}).policies.dir == POLICIES
    assert all((POLICIES / name / "policy.toml").is_file() for name in parse_config({}).policies.load)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_name_files_that_exist_from_any_folder(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # systemd starts the daemon in /var/lib/follower
    c = load_config(path)
    assert all((Path(c.policies.dir) / name / "policy.toml").is_file() for name in c.policies.load)
    if c.video.kind == "sdp" and path.name != "sim-bebop.toml":  # that one's SDP the simulated Bebop writes
        assert Path(c.video.url).is_file(), c.video.url


def test_the_demo_finds_the_installed_policies_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["demo", "--out", str(tmp_path / "out")])
    assert Path(args.policies) == POLICIES


def test_config_search_order():
    assert config_search_path({"XDG_CONFIG_HOME": "/x", "HOME": "/home/u"}, Path("/etc/f")) == [
        Path("/x/follower/follower.toml"), Path("/etc/f/follower.toml")]
    assert config_search_path({"HOME": "/home/u"}, Path("/etc/f"))[0] == Path("/home/u/.config/follower/follower.toml")
    # The XDG spec: a relative XDG_CONFIG_HOME is ignored.
    assert config_search_path({"XDG_CONFIG_HOME": "rel", "HOME": "/home/u"}, Path("/etc/f"))[0] == Path(
        "/home/u/.config/follower/follower.toml")
    assert config_search_path({}, Path("/etc/f")) == [Path("/etc/f/follower.toml")]


def test_find_config_takes_the_first_that_exists(tmp_path):
    user, system = tmp_path / "xdg" / "follower", tmp_path / "etc"
    env = {"XDG_CONFIG_HOME": str(tmp_path / "xdg")}
    assert find_config(None, env, system) is None
    system.mkdir()
    (system / "follower.toml").write_text("")
    assert find_config(None, env, system) == system / "follower.toml"
    user.mkdir(parents=True)
    (user / "follower.toml").write_text("")
    assert find_config(None, env, system) == user / "follower.toml"
    assert find_config(tmp_path / "given.toml", env, system) == tmp_path / "given.toml"


@pytest.fixture
def xdg(tmp_path, monkeypatch) -> Path:
    """$XDG_CONFIG_HOME/follower, empty."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    folder = tmp_path / "xdg" / "follower"
    folder.mkdir(parents=True)
    return folder


def test_commands_use_the_users_config_without_config(xdg, capsys):
    (xdg / "follower.toml").write_text("[daemon]\nrate_hz = 20\n")
    assert main(["config", "show"]) == 0
    assert json.loads(capsys.readouterr().out)["daemon"]["rate_hz"] == 20


@pytest.mark.skipif(Path("/etc/follower/follower.toml").exists(), reason="this machine has a system config")
def test_run_without_any_config_names_where_it_looked(xdg, capsys):
    assert main(["run"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(xdg / "follower.toml") in err and "/etc/follower/follower.toml" in err


def test_console_reads_the_daemons_endpoints_from_the_same_config(xdg, capsys):
    with Served() as served:
        (xdg / "follower.toml").write_text(f'[console]\nunauthenticated_loopback = true\n'
                                               f'command = "{served.server.command_endpoint}"\n'
                                           f'status = "{served.server.status_endpoint}"\n')
        assert main(["console", "status", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["state"] == "passive"


# -- follower config check: what the daemon needs at start ---------------------------------------------


def _check(capsys, path, ports: bool = False) -> tuple[int, list[str]]:
    """Ports only where the test is about them: the defaults (console 5555) may be held by another test."""
    code = main(["config", "check", *([] if ports else ["--no-ports"]), str(path)])
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines() if code else captured.out.strip().splitlines()


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _bound(kind: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, kind)
    sock.bind(("127.0.0.1", 0))
    if kind == socket.SOCK_STREAM:
        sock.listen()
    return sock


def _console() -> str:
    return (f'[console]\nunauthenticated_loopback = true\ncommand = "tcp://127.0.0.1:{free_port()}"\n'
            f'status = "tcp://127.0.0.1:{free_port()}"\n')


def test_check_passes_a_config_the_daemon_can_start_with(tmp_path, capsys):
    code, lines = _check(capsys, _write(tmp_path / "f.toml", f'[log]\ndir = "{tmp_path / "flights"}"\n' + _console()),
                         ports=True)
    assert code == 0 and lines == [f"{tmp_path / 'f.toml'}: ok"]


def test_check_refuses_a_policy_without_its_manifest(tmp_path, capsys):
    (tmp_path / "pol" / "a1").mkdir(parents=True)
    code, lines = _check(capsys, _write(tmp_path / "f.toml", '[policies]\ndir = "pol"\nload = ["a1"]\nactive = "a1"\n'))
    assert code == 2 and len(lines) == 1
    assert str(tmp_path / "pol" / "a1" / "policy.toml") in lines[0] and "no such file" in lines[0]


def test_check_refuses_a_missing_policy_folder(tmp_path, capsys):
    code, lines = _check(capsys, _write(tmp_path / "f.toml", '[policies]\ndir = "nowhere"\n'))
    assert code == 2 and lines == [f"error: {tmp_path / 'f.toml'}: policies.dir {tmp_path / 'nowhere'}: no such directory"]


def test_check_refuses_a_missing_sdp_file_unless_the_link_writes_it(tmp_path, capsys):
    code, lines = _check(capsys, _write(tmp_path / "f.toml", '[video]\nkind = "sdp"\nurl = "cam.sdp"\n'
                                                              '[link]\nkind = "bebop"\nhost = "127.0.0.1"\n'))
    assert code == 2 and any(f"video.url {tmp_path / 'cam.sdp'}: no such file" in line for line in lines)
    code, lines = _check(capsys, _write(tmp_path / "f.toml", '[video]\nkind = "sdp"\nurl = "cam.sdp"\n'
                                                              '[link]\nkind = "bebop"\nhost = "127.0.0.1"\n'
                                                              'sdp_path = "cam.sdp"\n'))
    assert not any("cam.sdp" in line for line in lines), lines


def test_check_refuses_missing_curve_keys(tmp_path, capsys):
    code, lines = _check(capsys, _write(tmp_path / "f.toml", '[console]\ncommand = "tcp://0.0.0.0:5555"\n'
                                                              'curve_secret_key = "keys/server.key_secret"\n'
                                                              'curve_authorized_keys = "keys/authorized"\n'))
    assert code == 2
    assert any(f"console.curve_secret_key {tmp_path / 'keys' / 'server.key_secret'}: no such file" in l for l in lines)
    assert any(f"console.curve_authorized_keys {tmp_path / 'keys' / 'authorized'}: no such directory" in l for l in lines)


def test_check_refuses_each_taken_port_with_one_line_naming_it(tmp_path, capsys):
    with _bound(socket.SOCK_DGRAM) as udp, _bound(socket.SOCK_STREAM) as tcp:
        udp_port, tcp_port = udp.getsockname()[1], tcp.getsockname()[1]
        path = _write(tmp_path / "f.toml", f'[video]\nkind = "rtsp"\nurl = "rtsp://127.0.0.1:8554/front"\n'
                                           f'[link]\nkind = "mavlink"\naddress = "udpin:127.0.0.1:{udp_port}"\n'
                                           f'[console]\nunauthenticated_loopback = true\ncommand = "tcp://127.0.0.1:{tcp_port}"\n'
                                           f'status = "tcp://127.0.0.1:{free_port()}"\n'
                                           f'[live]\nenabled = true\nport = {tcp_port}\n')
        code, lines = _check(capsys, path, ports=True)
    assert code == 2 and len(lines) == 3, lines
    assert f"link.address udpin:127.0.0.1:{udp_port}: cannot bind UDP 127.0.0.1:{udp_port}: in use" in lines[2]
    assert f"console.command tcp://127.0.0.1:{tcp_port}" in lines[0] and "in use" in lines[0]
    assert f"live 127.0.0.1:{tcp_port}" in lines[1]
    assert all(line.startswith(f"error: {path}: ") for line in lines)


def test_check_refuses_the_bebops_taken_ports(tmp_path, capsys):
    with _bound(socket.SOCK_DGRAM) as d2c:
        port = d2c.getsockname()[1]
        code, lines = _check(capsys, _write(tmp_path / "f.toml", f'[video]\nkind = "sdp"\nurl = "{CONFIGS / "bebop.sdp"}"\n'
                                                                  f'[link]\nkind = "bebop"\nhost = "127.0.0.1"\n'
                                                                  f'd2c_port = {port}\nstream_port = {free_port(socket.SOCK_DGRAM)}\n'
                                                                  f'stream_control_port = {free_port(socket.SOCK_DGRAM)}\n'
                                                                  + _console()), ports=True)
    assert code == 2 and len(lines) == 1 and f"link.d2c_port {port}: cannot bind UDP *:{port}: in use" in lines[0]


# -- follower station install ---------------------------------------------------------------------------


def test_station_install_into_a_root(tmp_path, capsys):
    assert main(["station", "install", "--root", str(tmp_path), "--vehicle", "bebop"]) == 0
    config = tmp_path / "etc" / "follower" / "follower.toml"
    c = load_config(config)
    assert c.log.dir == Path("/var/log/follower/flights") and c.link.kind == "bebop"
    assert Path(c.video.url) == tmp_path / "etc" / "follower" / "bebop.sdp" and Path(c.video.url).is_file()
    assert c.policies.dir == POLICIES
    unit = (tmp_path / "etc" / "systemd" / "system" / "follower.service").read_text()
    exec_start = next(line for line in unit.splitlines() if line.startswith("ExecStart="))
    program, *rest = exec_start.removeprefix("ExecStart=").split()
    assert Path(program).is_absolute() and Path(program).name == "follower"
    assert rest == ["run", "--config", "/etc/follower/follower.toml"]
    docs = next(line for line in unit.splitlines() if line.startswith("Documentation="))
    assert Path(docs.removeprefix("Documentation=file://")).is_file()
    shipped = SYSTEMD_UNIT.read_text().splitlines()
    installed = unit.splitlines()
    assert [a for a, b in zip(installed, shipped) if a != b] == [docs, exec_start] and len(installed) == len(shipped)
    assert (tmp_path / "var" / "lib" / "follower").is_dir() and (tmp_path / "var" / "log" / "follower" / "flights").is_dir()
    # An operator's edits are kept unless --force.
    config.write_text(config.read_text() + "\n# edited\n")
    assert main(["station", "install", "--root", str(tmp_path), "--vehicle", "bebop"]) == 0
    assert "# edited" in config.read_text() and "kept" in capsys.readouterr().out
    assert main(["station", "install", "--root", str(tmp_path), "--vehicle", "px4", "--force"]) == 0
    assert load_config(config).link.autopilot == "px4"


# -- the operator's view -----------------------------------------------------------------------------------


FULL_STATUS = {
    "time": 100.0, "state": "engaged", "reason": "engaged by operator", "policy": "a2", "policies": ["a1", "a2", "a3"],
    "inference_ms": 4.25, "ticks": 3000, "deadline_misses": 1, "late_inferences": 0, "faults": [],
    "frame_age": 0.041, "odometry_age": 0.032,
    "link": {"connection": "connected", "last_receive": 99.98, "accepts_commands": True, "reason": "",
             "mode": "GUIDED_NOGPS", "armed": True, "airborne": True,
             "battery": {"voltage_v": 11.94, "remaining_pct": 76.0},
             "codec": {"frames": 5210, "dropped": 3}, "transport": {"transport": "udpin:...", "reconnects": 0},
             "messages": [{"time": 90.0, "severity": "WARNING", "text": "EKF3 IMU0 is using GPS"},
                          {"time": 98.5, "severity": "INFO", "text": "Mode GUIDED_NOGPS"}]},
    "video": {"connection": "connected", "frames": 2990, "dropped": 2, "reconnects": 0},
    "flight_log": {"state": "writing", "written": 9000, "dropped": 0, "error": None, "where": "/var/log/f.mcap"},
}


def test_status_for_a_person_shows_what_a_ground_station_shows():
    from follower.commands.console import render_status

    text = render_status(FULL_STATUS)
    rows = dict(line.split(None, 1) if not line.startswith(" ") else ("", line.strip()) for line in text.splitlines())
    assert rows["state"].startswith("ENGAGED") and rows["faults"] == "none"
    assert rows["policy"] == "a2 of a1, a2, a3, inference 4.2 ms"
    assert rows["vehicle"] == "GUIDED_NOGPS, armed, airborne; accepts our commands"
    assert rows["battery"] == "11.9 V, 76 %"
    assert rows["link"] == "connected, heard 20 ms ago, odometry 32 ms old, 5210 frames received, 3 dropped"
    assert rows["video"].startswith("connected, frame 41 ms old")
    assert "EKF3 IMU0 is using GPS" in text and "Mode GUIDED_NOGPS" in text and " 1.5 s ago" in text


def test_status_for_a_person_without_battery_faults_or_anything():
    from follower.commands.console import render_status

    held = dict(FULL_STATUS, state="hold", faults=["frame 312 ms old"],
                link=dict(FULL_STATUS["link"], battery=None, messages=[], accepts_commands=False, reason="mode LOITER",
                          armed=None))
    text = render_status(held)
    assert "no battery report" in text and "frame 312 ms old" in text and "not ours: mode LOITER" in text
    assert "?, airborne" in text and "none from the vehicle" in text
    assert "state" in render_status({}) and "no link report" in render_status({"link": None})
    bebop = dict(FULL_STATUS, link={"connection": "connected", "rtt_ms": 12.4, "codec": {"sent": 3}})
    assert "round trip 12 ms" in render_status(bebop)
    # A HOLD says what it waits for: the operator (latched), or the hold-off.
    assert "latched: needs an operator's engage" in render_status(dict(held, latched=True))
    assert "engages again in 0.3 s" in render_status(dict(held, latched=False, resume_in=0.3))
    # Why a frame is corrupt, as the supervisor judged it, where one is.
    assert "\nframe " not in render_status(held)
    grey = render_status(dict(held, faults=["frame_corrupt"], frame_reason="frame is one flat colour (level spread 0.0)"))
    assert "frame       frame is one flat colour (level spread 0.0)" in grey


def test_console_status_is_for_a_person_and_json_for_scripts(capsys):
    with Served() as served:
        endpoint = served.server.command_endpoint
        assert main(["console", "status", "--endpoint", endpoint]) == 0
        text = capsys.readouterr().out
        assert text.splitlines()[0].split() == ["state", "PASSIVE"] and "policy" in text
        assert main(["console", "status", "--json", "--endpoint", endpoint]) == 0
        assert json.loads(capsys.readouterr().out)["state"] == "passive"


def test_watch_into_a_pipe_that_closes_ends_quietly():
    with Served() as served:
        served.status = {"state": "hold"}
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        watch = subprocess.Popen([sys.executable, "-m", "follower.cli", "console", "watch", "--status-endpoint",
                                  served.server.status_endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        try:
            assert json.loads(watch.stdout.readline()) == {"state": "hold"}  # as `| head -1` reads
            watch.stdout.close()
            code = watch.wait(timeout=20)
        finally:
            watch.kill()
        err = watch.stderr.read().decode()
    assert code == 0 and err == "", err


# -- -v / -q and progress lines ----------------------------------------------------------------------------


def test_heartbeat_speaks_every_so_often_and_not_with_quiet(capsys):
    from follower.cli import setup_logging
    from follower.progress import Heartbeat, say

    now = [0.0]
    setup_logging()
    beat = Heartbeat("demo", every=5.0, clock=lambda: now[0])
    said = []
    for t in range(0, 16):
        now[0] = float(t)
        said.append(beat.beat(f"{t} s"))
    assert [t for t, s in enumerate(said) if s] == [5, 10, 15]
    assert capsys.readouterr().err.splitlines() == ["demo: 5 s", "demo: 10 s", "demo: 15 s"]
    setup_logging(quiet=True)
    say("where it listens")
    now[0] = 100.0
    beat.beat("late")
    assert capsys.readouterr().err == ""
    setup_logging()


def test_verbose_and_quiet_are_global_and_exclusive(capsys):
    from follower.cli import log_level

    assert main(["-q", "-v", "--version"]) == 2 and "not allowed with" in capsys.readouterr().err
    assert main(["-vv", "config", "--help"]) == 0
    import logging

    assert [log_level(0, False), log_level(1, False), log_level(2, False), log_level(0, True)] == [
        logging.WARNING, logging.INFO, logging.DEBUG, logging.ERROR]


def test_ffmpeg_and_opencv_messages_become_log_lines():
    """A real OpenCV open that fails (FFmpeg's "Connection refused", OpenCV's WARN) in a process whose
    stderr is routed: each native line comes out once, as a log line with our logger and level."""
    code = textwrap.dedent("""
        import logging, sys, time
        from follower.video.native_log import route_native_stderr
        assert route_native_stderr()
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        import cv2
        cv2.VideoCapture("rtsp://127.0.0.1:1/x", cv2.CAP_FFMPEG)
        print("python's own stderr", file=sys.stderr, flush=True)
        time.sleep(0.3)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines.count("python's own stderr") == 1
    native = [line for line in lines if line != "python's own stderr"]
    assert native and all(line.startswith(("WARNING follower.video.native: ", "ERROR follower.video.native: ",
                                           "INFO follower.video.native: ")) for line in native), lines
    assert any("Connection refused" in line for line in native) and any("[ WARN" in line for line in native)


def test_check_without_ports_while_the_daemon_holds_them(tmp_path, capsys):
    with _bound(socket.SOCK_STREAM) as tcp:
        port = tcp.getsockname()[1]
        path = _write(tmp_path / "f.toml", f'[console]\nunauthenticated_loopback = true\ncommand = "tcp://127.0.0.1:{port}"\n'
                                           f'[log]\ndir = "{tmp_path / "flights"}"\n')
        assert _check(capsys, path, ports=True)[0] == 2
        assert _check(capsys, path)[0] == 0
