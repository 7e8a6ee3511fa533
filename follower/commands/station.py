"""`follower station install`: set up this machine as a ground station from the installed package.

    sudo follower station install --vehicle ardupilot      # or px4, bebop, sim
    follower station install --root /tmp/station           # the same files under a folder (a try, tests)

Puts in place, each only if missing (--force replaces the config and the unit):

    /etc/follower/follower.toml          the example config of --vehicle (follower/shipped/configs), with
                                         log.dir = /var/log/follower/flights (bebop: bebop.sdp beside it)
    /etc/systemd/system/follower.service the shipped unit, ExecStart= this installation's `follower`
                                         and Documentation= its docs/operations.md
    /var/lib/follower, /var/log/follower/flights   the daemon's working folder and its flight logs

and, on the real root only, the system user `follower` (in dialout, for serial links), owner of the two
folders. The unit is not enabled: check the config, then `systemctl enable --now follower`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from follower.commands.args import InputDir
from follower.files import replacing

VEHICLES = ("ardupilot", "px4", "bebop", "sim")
USER = "follower"
CONFIG = Path("etc/follower/follower.toml")
UNIT = Path("etc/systemd/system/follower.service")
STATE_DIR = Path("var/lib/follower")
LOG_DIR = Path("var/log/follower/flights")
UNIT_EXEC = "ExecStart=/opt/follower/bin/follower "  # the shipped unit's, for a venv at /opt/follower
UNIT_DOCS = "Documentation=file:///opt/follower/docs/operations.md"


def register(sub) -> None:
    p = sub.add_parser("station", help="set up a ground station from the installed package (config, unit, user)")
    ssub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    i = ssub.add_parser("install", help="put the config, the systemd unit, the folders and the user in place",
                        description=__doc__.split("\n\n")[0])
    i.add_argument("--vehicle", choices=VEHICLES, default="ardupilot", help="which example config (default ardupilot)")
    i.add_argument("--root", type=InputDir(), default=Path("/"),
                   help="install under this folder instead of / (no user is created there)")
    i.add_argument("--force", action="store_true", help="replace an existing config and unit")
    i.set_defaults(handler=_install)


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def follower_executable() -> Path:
    """This installation's `follower` script: beside the interpreter (a venv), else on PATH."""
    beside = Path(sys.executable).parent / "follower"
    found = beside if beside.is_file() else shutil.which("follower")
    return Path(found).absolute() if found else beside


def station_config(vehicle: str) -> str:
    """The example config of `vehicle`, with the flight logs where the unit lets the daemon write."""
    from follower.shipped import CONFIGS

    text = (CONFIGS / f"{vehicle}.toml").read_text()
    if "\n[log]" not in f"\n{text}":
        text = text.rstrip("\n") + f'\n\n[log]\ndir = "/{LOG_DIR}"  # the unit\'s LogsDirectory=\n'
    return text


def station_unit(executable: Path) -> str:
    """The shipped unit with ExecStart= this installation's `follower`, Documentation= its docs."""
    from follower.shipped import OPERATIONS, SYSTEMD_UNIT

    text = SYSTEMD_UNIT.read_text()
    for line in (UNIT_EXEC, UNIT_DOCS):
        if line not in text:
            raise ValueError(f"{SYSTEMD_UNIT}: no {line.strip()!r} line to point at this installation")
    return text.replace(UNIT_EXEC, f"ExecStart={executable} ").replace(UNIT_DOCS, f"Documentation={OPERATIONS.as_uri()}")


def _install(args) -> int:
    root = Path(args.root)
    real = root.resolve() == Path("/")
    if real and os.geteuid() != 0:
        return _fail("installing into / needs root: run it with sudo, or give --root DIR to try it in a folder")
    from follower.shipped import CONFIGS

    files = {root / CONFIG: station_config(args.vehicle), root / UNIT: station_unit(follower_executable())}
    if args.vehicle == "bebop":
        files[root / CONFIG.parent / "bebop.sdp"] = (CONFIGS / "bebop.sdp").read_text()
    try:
        if real:
            _add_user()
        for folder in (STATE_DIR, LOG_DIR.parent, LOG_DIR):
            (root / folder).mkdir(parents=True, exist_ok=True, mode=0o750)
            if real:
                shutil.chown(root / folder, USER, USER)  # systemd's StateDirectory=/LogsDirectory= would too
            print(f"folder  {root / folder}")
        for path, text in files.items():
            if path.exists() and not args.force:
                print(f"kept    {path} (already there; --force replaces it)")
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            with replacing(path) as partial:  # never half a config
                partial.write_text(text)
                if real and path.suffix != ".service":  # the config may hold addresses: not for every user
                    shutil.chown(partial, "root", USER)
                    partial.chmod(0o640)
            print(f"wrote   {path}")
    except (OSError, subprocess.CalledProcessError, LookupError) as exc:
        return _fail(f"station install: {exc}")
    config = Path("/") / CONFIG if real else root / CONFIG
    print(f"\nnext: edit {config} (addresses of your vehicle and camera), then")
    print(f"  follower config check {config}")
    print("  sudo systemctl daemon-reload && sudo systemctl enable --now follower")
    return 0


def _add_user() -> None:
    import pwd

    try:
        pwd.getpwnam(USER)
        print(f"user    {USER} (already there)")
        return
    except KeyError:
        pass
    subprocess.run(["useradd", "--system", "--home-dir", f"/{STATE_DIR}", "--shell", "/usr/sbin/nologin",
                    "--groups", "dialout", USER], check=True)
    print(f"user    {USER} (created, in dialout)")
