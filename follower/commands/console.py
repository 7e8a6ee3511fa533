"""`follower console ...`: talk to a running daemon's console (see follower.daemon.console).

    follower console status | policies | use NAME | engage | hold | land | release
    follower console takeoff | guided | arm | disarm | emergency     (the vehicle itself; operator only)
    follower console set PARAM VALUE
    follower console watch [--count N]
    follower console keys --out DIR [--client NAME]

Endpoints come from --endpoint / --status-endpoint, else from the [console] section of --config FILE
or of the config `follower run` finds on its own (follower.config.config_search_path), else the
daemon's defaults: ipc:// sockets in its runtime directory ($RUNTIME_DIRECTORY, else
$XDG_RUNTIME_DIR/follower or /tmp/follower-UID where a daemon listens; else systemd's /run/follower;
follower.daemon.console.find_endpoints). CURVE keys: --keys DIR (the folder `keys` wrote), else the
folder of the config's console.curve_secret_key when the config sets one. `status` prints a summary
for a person (render_status); every other reply, and `status --json`, is printed as JSON, and `watch`
prints one JSON line per message. A refused request or no answer within --timeout prints one line on
stderr and exits 1.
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
        elif name == "status":
            a.add_argument("--json", action="store_true", help="the whole status as JSON (for scripts)")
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
    from follower.config import ConfigError, ConsoleSection, find_config, load_config
    from follower.daemon.console import CurveClientKeys, find_endpoints

    section = ConsoleSection()
    # Both endpoints given: no config is looked for (one found but unreadable must not refuse them).
    path = find_config(args.config) if not (args.endpoint and args.status_endpoint) else args.config
    if path is not None:
        try:
            section = load_config(path).console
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
    print(render_status(reply) if args.action == "status" and not args.json else to_json(reply, indent=2))
    return 0


# -- the status for a person ---------------------------------------------------------------------------

MESSAGES_SHOWN = 5


def _ms(seconds) -> str:
    return "-" if not isinstance(seconds, (int, float)) else f"{seconds * 1000:.0f} ms"


def _flag(value, yes: str, no: str) -> str:
    return "?" if value is None else yes if value else no


def _battery(battery) -> str:
    if not isinstance(battery, dict):
        return "no battery report"
    parts = []
    if isinstance(battery.get("voltage_v"), (int, float)):
        parts.append(f"{battery['voltage_v']:.1f} V")
    if isinstance(battery.get("remaining_pct"), (int, float)):
        parts.append(f"{battery['remaining_pct']:.0f} %")
    return ", ".join(parts) or "no battery report"


def _link_quality(link: dict) -> str:
    """What the adapter counts of the link's quality (MAVLink: frames and drops; Bebop: round trip)."""
    parts = []
    rtt = link.get("rtt_ms")
    if isinstance(rtt, (int, float)):
        parts.append(f"round trip {rtt:.0f} ms")
    codec = link.get("codec") if isinstance(link.get("codec"), dict) else {}
    if isinstance(codec.get("frames"), int):
        parts.append(f"{codec['frames']} frames received")
    if isinstance(codec.get("dropped"), int):
        parts.append(f"{codec['dropped']} dropped")
    transport = link.get("transport") if isinstance(link.get("transport"), dict) else {}
    if isinstance(transport.get("reconnects"), int) and transport["reconnects"]:
        parts.append(f"{transport['reconnects']} reconnects")
    return "".join(f", {p}" for p in parts)


def render_status(status: dict) -> str:
    """The daemon's status as a short report for the operator, the way a ground control station shows
    it: state and policy, the vehicle, battery, link and video quality, faults, the vehicle's last
    messages. Keys a daemon does not send show as "?" or "-"; `--json` has everything."""
    now = status.get("time")
    link = status.get("link") if isinstance(status.get("link"), dict) else None
    video = status.get("video") if isinstance(status.get("video"), dict) else None
    rows = []
    state = str(status.get("state", "?")).upper()
    reason = status.get("reason") or ""
    waiting = ""
    if status.get("latched"):
        waiting = "; latched: needs an operator's engage"
    elif isinstance(status.get("resume_in"), (int, float)):
        waiting = f"; engages again in {status['resume_in']:.1f} s"
    rows.append(("state", f"{state}" + (f" ({reason})" if reason and reason != state.lower() else "") + waiting))
    policy = status.get("policy", "?")
    policies = status.get("policies")
    loaded = f" of {', '.join(policies)}" if isinstance(policies, list) else ""
    inference = status.get("inference_ms")
    latency = f", inference {inference:.1f} ms" if isinstance(inference, (int, float)) else ""
    rows.append(("policy", f"{policy}{loaded}{latency}"))
    faults = status.get("faults") or []
    rows.append(("faults", ", ".join(map(str, faults)) if faults else "none"))
    if status.get("frame_reason"):  # why the frame is black or corrupt, in the supervisor's words
        rows.append(("frame", str(status["frame_reason"])))
    if link is None:
        rows.append(("vehicle", "no link report"))
    else:
        mode = link.get("mode") or "mode ?"
        commands = "accepts our commands" if link.get("accepts_commands") else f"not ours: {link.get('reason') or '?'}"
        rows.append(("vehicle", f"{mode}, {_flag(link.get('armed'), 'armed', 'disarmed')}, "
                                f"{_flag(link.get('airborne'), 'airborne', 'on the ground')}; {commands}"))
        rows.append(("battery", _battery(link.get("battery"))))
        heard = link.get("last_receive")
        ago = f", heard {_ms(now - heard)} ago" if isinstance(heard, (int, float)) and isinstance(now, (int, float)) else ""
        rows.append(("link", f"{link.get('connection', '?')}{ago}, odometry {_ms(status.get('odometry_age'))} old"
                             + _link_quality(link)))
    if video is not None:
        rows.append(("video", f"{video.get('connection', '?')}, frame {_ms(status.get('frame_age'))} old, "
                              f"{video.get('frames', '?')} frames, {video.get('dropped', '?')} dropped, "
                              f"{video.get('reconnects', '?')} reconnects"))
    rows.append(("ticks", f"{status.get('ticks', '?')}, {status.get('deadline_misses', '?')} deadline misses, "
                          f"{status.get('late_inferences', '?')} late inferences"))
    log = status.get("flight_log")
    if isinstance(log, dict):
        error = f": {log['error']}" if log.get("error") else ""
        rows.append(("flight log", f"{log.get('state', '?')}{error} ({log.get('written', '?')} written, "
                                   f"{log.get('dropped', '?')} dropped) {log.get('where', '')}".rstrip()))
    messages = link.get("messages") if link else None
    if isinstance(messages, list) and messages:
        for i, m in enumerate(messages[-MESSAGES_SHOWN:]):
            m = m if isinstance(m, dict) else {}
            when = m.get("time")
            ago = f"{now - when:5.1f} s ago " if isinstance(when, (int, float)) and isinstance(now, (int, float)) else ""
            rows.append(("messages" if i == 0 else "", f"{ago}{m.get('severity', '?'):<8} {m.get('text', '')}"))
    else:
        rows.append(("messages", "none from the vehicle"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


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
