"""systemd/follower.service: the keys the daemon's safety and supervision rely on, and (where
systemd-analyze exists) systemd's own verdict on the unit."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parent.parent / "systemd" / "follower.service"


def parse(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> every value (systemd keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, line
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


@pytest.fixture(scope="module")
def unit():
    return parse(UNIT.read_text())


def one(unit, section, key) -> str:
    values = unit[section][key]
    assert len(values) == 1, (key, values)
    return values[0]


def test_notify_watchdog_restart(unit):
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    assert 1 <= float(one(unit, "Service", "WatchdogSec")) <= 5
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_runs_the_daemon_with_the_system_config(unit):
    exec_start = one(unit, "Service", "ExecStart").split()
    assert Path(exec_start[0]).name == "follower" and Path(exec_start[0]).is_absolute()
    assert exec_start[1:] == ["run", "--config", "/etc/follower/follower.toml"]


def test_unprivileged_and_hardened(unit):
    s = unit["Service"]
    assert one(unit, "Service", "User") not in ("root", "0") and "DynamicUser" not in s
    assert one(unit, "Service", "ProtectSystem") == "strict"
    for key in ("ProtectHome", "PrivateTmp", "NoNewPrivileges", "ProtectKernelTunables", "ProtectKernelModules",
                "ProtectControlGroups", "RestrictSUIDSGID", "LockPersonality"):
        assert one(unit, "Service", key) == "yes", key
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    # The flight logs must stay writable under ProtectSystem=strict.
    assert "/var/log/follower" in one(unit, "Service", "ReadWritePaths").split()
    assert one(unit, "Service", "LogsDirectory") == "follower"


def test_sigterm_reaches_the_daemon_first(unit):
    assert one(unit, "Service", "KillSignal") == "SIGTERM"
    assert one(unit, "Service", "KillMode") in ("mixed", "control-group")
    assert float(one(unit, "Service", "TimeoutStopSec")) >= 5


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify(tmp_path):
    # verify insists that ExecStart exists: point it at this environment's follower entry point.
    follower = Path(sys.executable).with_name("follower")
    if not follower.exists():
        pytest.skip("the follower entry point is not installed in this environment")
    text = UNIT.read_text().replace("/opt/follower/bin/follower", str(follower))
    copy = tmp_path / "follower.service"
    copy.write_text(text)
    p = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "follower.service" not in p.stderr, p.stderr


def test_ahead_of_other_work_but_not_real_time(unit):
    assert -20 <= int(one(unit, "Service", "Nice")) < 0
    assert one(unit, "Service", "RestrictRealtime") == "yes" and "CPUSchedulingPolicy" not in unit["Service"]


def test_the_console_sockets_live_in_a_runtime_directory_of_the_daemons_user_and_group(unit):
    from follower.daemon.console import SYSTEMD_RUNTIME_DIR, default_endpoints

    name = one(unit, "Service", "RuntimeDirectory")
    mode = int(one(unit, "Service", "RuntimeDirectoryMode"), 8)
    assert mode & 0o007 == 0 and mode & 0o020 == 0, "others must not enter it, nor the group write to it"
    assert one(unit, "Service", "Group") not in ("root", "0")
    # systemd sets RUNTIME_DIRECTORY=/run/<name>; `follower console` looks there without a config.
    assert Path("/run") / name == SYSTEMD_RUNTIME_DIR
    assert default_endpoints({"RUNTIME_DIRECTORY": f"/run/{name}"}, create=False)[0] == f"ipc:///run/{name}/console.sock"
    assert "AF_UNIX" in one(unit, "Service", "RestrictAddressFamilies").split()
