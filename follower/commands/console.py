"""`follower console ...`: talk to a running daemon's console (see follower.daemon.console).

    follower console status | policies | use NAME | engage | hold | land | release
    follower console takeoff | guided | arm | disarm | emergency     (the vehicle itself; operator only)
    follower console set PARAM VALUE
    follower console watch [--count N]
    follower console keys --out DIR [--client NAME]

Endpoints come from --endpoint / --status-endpoint, else from --config FILE's [console] section,
else the daemon's defaults: ipc:// sockets in its runtime directory ($RUNTIME_DIRECTORY, else
$XDG_RUNTIME_DIR/follower or /tmp/follower-UID where a daemon listens; else systemd's
/run/follower; follower.daemon.console.find_endpoints). CURVE keys: --keys DIR (the folder `keys`
wrote), else the folder of the config's console.curve_secret_key when the config sets one. Replies are printed as JSON; a refused
request or no answer within --timeout prints one line on stderr and exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import math
from pathlib import Path

from follower.commands.args import TIMEOUT, Endpoint, InputDir, InputFile, OutputDir, count, simple_name
from follower.core.jsonable import dumps, to_json

ACTIONS = {
    "status": "the daemon's state, policy, faults and input ages",
    "policies": "the loaded policies and which one is active",
    "use": "switch the active policy (takes effect on the next tick)",
    "engage": "let the policy fly (refused while a fault is present)",
    "hold": "hover and stay hovering",
    "land": "land the vehicle",
    "release": "from hold: stop sending commands (passive)",
    "set": "set a runtime parameter",
}
# Actions on the vehicle itself (follower.core.io.VEHICLE_ACTIONS), sent as {"cmd": "vehicle", "action": ...}.
VEHICLE = {
    "takeoff": "arm and take off to hover (the vehicle's own take-off)",
    "guided": "put the vehicle in the mode that accepts our commands (GUIDED_NOGPS, OFFBOARD)",
    "arm": "arm the motors",
    "disarm": "disarm the motors (refused in the air)",
    "emergency": "cut the motors now (Bebop); MAVLink vehicles: use the RC kill switch",
}


def register(sub) -> None:
    p = sub.add_parser("console", help="talk to a running daemon (status, use, engage, hold, land, watch, keys)",
                       description=__doc__.split("\n\n")[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE", type=InputFile(), help="daemon config whose [console] section names the endpoints")
    common.add_argument("--endpoint", metavar="EP", type=Endpoint(), help="command (REP) endpoint, e.g. ipc:///run/follower/console.sock")
    common.add_argument("--status-endpoint", metavar="EP", type=Endpoint(), help="status (PUB) endpoint, for watch")
    common.add_argument("--timeout", type=TIMEOUT, default=2.0, metavar="S",
                        help="seconds to wait for the daemon, above 0 and at most 3600 (default 2)")
    common.add_argument("--keys", metavar="DIR", type=InputDir(), help="CURVE key folder from `follower console keys`")
    common.add_argument("--client", default="client", metavar="NAME", type=simple_name, help="client key name in --keys (default client)")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, help_text in {**ACTIONS, **VEHICLE}.items():
        a = csub.add_parser(name, help=help_text, parents=[common])
        if name == "use":
            a.add_argument("policy", metavar="NAME")
        elif name == "set":
            a.add_argument("param", metavar="PARAM")
            a.add_argument("value", metavar="VALUE", help="a JSON number, true/false, or text")
        a.set_defaults(handler=_request)
    w = csub.add_parser("watch", help="print the status stream, one JSON line per message", parents=[common])
    w.add_argument("--count", type=count(), metavar="N", help="exit after N messages (with --timeout: exit 1 if silent)")
    w.set_defaults(handler=_watch)
    k = csub.add_parser("keys", help="generate server and client CURVE key pairs")
    k.add_argument("--out", required=True, metavar="DIR", type=OutputDir(), help="folder for the keys (authorized client keys go in DIR/authorized)")
    k.add_argument("--client", default="client", metavar="NAME", type=simple_name, help="client key name (default client)")
    k.add_argument("--force", action="store_true", help="replace an existing server key (its clients lose access)")
    k.set_defaults(handler=_keys)


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 1


class _Refused(Exception):
    """A local problem (bad config, unreadable keys); str() is the message."""


def _settings(args):
    """(command endpoint, status endpoint, CurveClientKeys | None) from the arguments."""
    from follower.config import ConfigError, ConsoleSection, load_config
    from follower.daemon.console import CurveClientKeys, find_endpoints

    section = ConsoleSection()
    if args.config:
        try:
            section = load_config(args.config).console
        except ConfigError as exc:
            raise _Refused(str(exc)) from None
    keys_dir = args.keys or (Path(section.curve_secret_key).parent if section.curve_secret_key else None)
    curve = None
    if keys_dir:
        try:
            curve = CurveClientKeys.from_dir(keys_dir, args.client)
        except (OSError, ValueError) as exc:
            raise _Refused(f"cannot load CURVE keys from {keys_dir}: {exc}") from None
    command, status = section.command, section.status
    if command is None or status is None:  # the daemon's default: its runtime directory's sockets
        default_command, default_status = find_endpoints()
        command, status = command or default_command, status or default_status
    return args.endpoint or command, args.status_endpoint or status, curve


def _value(text: str):
    """A JSON number, true/false or string; anything else (NaN, Infinity, lists) is sent as text,
    so the request stays strict JSON and the daemon names the bad value."""
    try:
        value = json.loads(text)
    except ValueError:
        return text
    if isinstance(value, float) and not math.isfinite(value):
        return text
    return value if isinstance(value, (int, float, bool, str)) else text


def _request(args) -> int:
    from follower.daemon.console import ConsoleClient, ConsoleTimeout

    try:
        endpoint, _, curve = _settings(args)
    except _Refused as exc:
        return _fail(str(exc))
    request = {"cmd": args.action}
    if args.action in VEHICLE:
        request = {"cmd": "vehicle", "action": args.action}
    elif args.action == "use":
        request["policy"] = args.policy
    elif args.action == "set":
        request.update(param=args.param, value=_value(args.value))
    with ConsoleClient(endpoint, timeout=args.timeout, curve=curve) as client:
        try:
            reply = client.request(request)
        except ConsoleTimeout as exc:
            return _fail(str(exc))
    if not reply.get("ok", False):
        return _fail(str(reply.get("error", reply)))
    print(to_json(reply, indent=2))
    return 0


def _watch(args) -> int:
    from follower.daemon.console import StatusWatcher

    try:
        _, endpoint, curve = _settings(args)
    except _Refused as exc:
        return _fail(str(exc))
    seen = 0
    warned = False
    with StatusWatcher(endpoint, curve=curve) as watcher:
        while args.count is None or seen < args.count:
            status = watcher.next(timeout=args.timeout)
            if status is None:
                if args.count is not None:
                    return _fail(f"no status from {endpoint} within {args.timeout:g} s (is the daemon running?)")
                if not warned:
                    print(f"waiting: no status from {endpoint} for {args.timeout:g} s", file=sys.stderr)
                    warned = True
                continue
            warned = False
            seen += 1
            print(dumps(status).decode(), flush=True)
    return 0


def _keys(args) -> int:
    from follower.daemon.console import create_keys

    try:
        paths = create_keys(args.out, client=args.client, force=args.force)
    except (OSError, ValueError) as exc:
        return _fail(str(exc))
    out = Path(args.out).resolve()
    print(f"server key pair:  {paths['server_public']}, {paths['server_secret']}")
    print(f"client key pair:  {paths['client_public']}, {paths['client_secret']}")
    print(f"authorized keys:  {paths['authorized']} (copy further client .key files here)")
    print("\nin the daemon's config:\n")
    print("[console]")
    print('command = "tcp://0.0.0.0:5555"')
    print('status = "tcp://0.0.0.0:5556"')
    print(f'curve_secret_key = "{out / "server.key_secret"}"')
    print(f'curve_authorized_keys = "{out / "authorized"}"')
    print(f"\non a client: follower console status --endpoint tcp://HOST:5555 --keys DIR --client {args.client}")
    print("(DIR holding server.key and the client's .key_secret)")
    return 0
