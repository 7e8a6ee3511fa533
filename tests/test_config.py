"""Configuration: every shipped file loads; bad ones give one clear line and exit status 2."""

import subprocess
import sys
from pathlib import Path

import pytest

from follower.cli import main
from follower.config import ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_load(path):
    config = load_config(path)
    assert config.daemon.rate_hz == 30


def test_defaults_are_the_designs():
    c = parse_config({})
    assert c.link.kind == "sim" and c.video.kind == "sim"
    assert c.supervisor.frame_max_age_ms == 150 and c.supervisor.odometry_max_age_ms == 500
    assert c.fence.x == (-2.4, 2.4) and c.fence.z == (0.5, 2.0) and c.fence.delay == 0.1
    assert c.controller is None  # each A1 policy flies with its manifest's controller parameters
    assert parse_config({"controller": {"distance": 2.0}}).controller.tau == 0.5
    assert c.console.command is None and not c.console.unauthenticated_loopback  # ipc:// in the runtime directory


@pytest.mark.parametrize(
    "data, message",
    [
        ({"fence": {"margin": -1}}, "fence.margin = -1"),
        ({"daemon": {"rate_hz": "fast"}}, "daemon.rate_hz = 'fast'"),
        ({"daemon": {"rate": 30}}, "unknown key 'daemon.rate'"),
        ({"link": {"kind": "mavlink", "adress": "udpin:0.0.0.0:14550"}}, "unknown key 'link.adress'"),
        ({"link": {"kind": "carrier-pigeon"}}, "link.kind = 'carrier-pigeon'"),
        ({"video": {"kind": "rtsp"}}, "missing key 'video.url'"),
        ({"fence": {"x": [2.0, -2.0]}}, "fence.x must be"),
        ({"policies": {"load": ["a1"], "active": "a2"}}, "policies.active='a2'"),
        ({"console": {"command": "tcp://0.0.0.0:5555"}}, "curve_secret_key"),
        ({"supervisor": {"frame_max_age_ms": 0}}, "supervisor.frame_max_age_ms = 0"),
    ],
)
def test_bad_values_name_the_key(data, message):
    with pytest.raises(ConfigError, match=None) as info:
        parse_config(data, "x.toml")
    text = str(info.value)
    assert text.startswith("x.toml: ") and message in text and "\n" not in text


def test_remote_console_with_curve_keys_is_accepted(tmp_path):
    c = parse_config(
        {"console": {"command": "tcp://0.0.0.0:5555", "curve_secret_key": str(tmp_path / "server.key_secret"),
                     "curve_authorized_keys": str(tmp_path)}}
    )
    assert c.console.command == "tcp://0.0.0.0:5555"


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[daemon\nrate_hz = 30\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_cli_check_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[link]\nkind = "mavlink"\ndeadman_ms = 99999\n')
    proc = subprocess.run(
        [sys.executable, "-m", "follower.cli", "config", "check", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "link.deadman_ms = 99999" in lines[0] and str(bad) in lines[0]
    assert proc.stdout == ""


def test_cli_check_accepts_a_good_file(capsys):
    # --no-ports: the Bebop's fixed ports (43210 lies in the ephemeral range) may be held by any test's socket.
    assert main(["config", "check", "--no-ports", str(ROOT / "configs" / "bebop.toml")]) == 0
    assert "ok" in capsys.readouterr().out


def test_mavlink_vehicle_ids_and_signing_key(tmp_path):
    link = parse_config({"link": {"kind": "mavlink"}}).link
    assert (link.vehicle_system_id, link.vehicle_component_id, link.signing_key) == (1, 1, None)
    key = tmp_path / "mavlink.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o644)
    with pytest.raises(ConfigError) as exc:
        parse_config({"link": {"kind": "mavlink", "signing_key": str(key)}}, "c.toml")
    message = str(exc.value)
    assert message.startswith("c.toml: link.signing_key = '")  # the value itself may be shown cut
    assert message.endswith(f": mode 0644 lets others read it; it must be 0600 (chmod 600 {key})")
    assert "\n" not in message
    key.chmod(0o600)
    assert parse_config({"link": {"kind": "mavlink", "signing_key": str(key)}}).link.signing_key == key
    key.write_text("not a key\n")
    with pytest.raises(ConfigError, match="64 hexadecimal digits"):
        parse_config({"link": {"kind": "mavlink", "signing_key": str(key)}})
    with pytest.raises(ConfigError, match="no such file .*follower mavlink keygen"):
        parse_config({"link": {"kind": "mavlink", "signing_key": str(tmp_path / "missing")}})
