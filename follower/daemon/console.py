"""The operator console over ZMQ: a REP socket for commands and a PUB socket for status.

Server (in the daemon): `ConsoleServer(config, handler)` binds both sockets. It is synchronous and
never blocks: the asyncio tick calls `poll()` once per tick (at 30 Hz a command waits at most one
tick) and `publish_if_due(now, make_status)` every tick (status goes out at 10 Hz). No thread, no
zmq.asyncio, so the handler always runs on the loop's thread, between ticks, and can touch the
runtime's state without locks. (With CURVE, zmq.auth's ThreadAuthenticator answers ZAP requests in
its own thread; it never calls our code.)

Requests are one JSON object per message, validated with pydantic before the handler sees them:

    {"cmd": "status"} | {"cmd": "policies"} | {"cmd": "use", "policy": "a2"} | {"cmd": "engage"}
    | {"cmd": "hold"} | {"cmd": "land"} | {"cmd": "release"} | {"cmd": "set", "param": P, "value": V}
    | {"cmd": "vehicle", "action": "arm" | "disarm" | "takeoff" | "guided" | "emergency"}

Anything else (not JSON, not an object, NaN, a key twice in one object, over MAX_REQUEST bytes, nested
deeper than MAX_DEPTH, several frames, an unknown command, a missing or extra or mistyped argument;
a bad `set` value is named with its parameter and the types allowed) gets {"ok": false,
"error": "..."} and the handler is not called. Nothing a client sends can raise out of poll(): an
unexpected exception anywhere in parsing, handling or answering is logged, counted in
`ConsoleServer.errors`, and answered with an error reply; the tick goes on. A handler that raises,
or returns something that is not a JSON object, also gives an error reply: a REP socket must answer every request, or that client is stuck. Messages over
MAX_WIRE bytes are refused by libzmq itself (ZMQ_MAXMSGSIZE: the peer is disconnected without a
reply), so a client cannot make the daemon allocate much.

Status messages are two frames: the topic b"status" and a JSON object.

Who may connect: by default both sockets are ipc:// files in the daemon's runtime directory
(`runtime_dir`: systemd's RuntimeDirectory, else a private folder), mode 0660, so only the daemon's
user and group reach them; TCP needs CURVE keys, or, on loopback, the config's explicit
`unauthenticated_loopback` (follower.config.ConsoleSection; docs/operations.md, "Threat model").

Client: `ConsoleClient(endpoint).request({...})` with a timeout (raises ConsoleTimeout, and opens
a fresh socket afterwards, since a REQ socket without its reply cannot send again); `StatusWatcher`
subscribes to status. Both take optional CurveClientKeys.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import re
import shutil
import socket
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Union

import zmq
import zmq.auth
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr, TypeAdapter, ValidationError

from follower.core.io import VEHICLE_ACTIONS
from follower.daemon.jsonable import dumps

log = logging.getLogger(__name__)

MAX_REQUEST = 4096  # bytes: larger requests get an error reply
MAX_WIRE = 65536  # bytes: ZMQ_MAXMSGSIZE; larger messages are dropped by libzmq with the connection
STATUS_TOPIC = b"status"
STATUS_PERIOD = 0.1  # s: 10 Hz
MAX_PER_POLL = 16  # requests served per poll(), so a flood cannot stretch a tick
MAX_DEPTH = 8  # nesting of JSON arrays/objects; deeper requests are refused before json.loads recurses


# -- request shapes -----------------------------------------------------------------------------


class _Req(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StatusReq(_Req):
    cmd: Literal["status"]


class PoliciesReq(_Req):
    cmd: Literal["policies"]


class UseReq(_Req):
    cmd: Literal["use"]
    policy: StrictStr = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")


class EngageReq(_Req):
    cmd: Literal["engage"]


class HoldReq(_Req):
    cmd: Literal["hold"]


class LandReq(_Req):
    cmd: Literal["land"]


class ReleaseReq(_Req):
    cmd: Literal["release"]


class VehicleReq(_Req):
    """An operator's action on the vehicle itself (follower.core.io.VEHICLE_ACTIONS)."""

    cmd: Literal["vehicle"]
    action: Literal[VEHICLE_ACTIONS]


class SetReq(_Req):
    cmd: Literal["set"]
    param: StrictStr = Field(pattern=r"^[a-z_][a-z0-9_.]{0,63}$")
    # Strict: "1" stays a string, true stays a bool; the handler decides what the parameter accepts.
    # Finite: JSON has no NaN, but 1e400 parses as infinity.
    value: Union[StrictBool, StrictInt, Annotated[StrictFloat, Field(allow_inf_nan=False)],
                 Annotated[StrictStr, Field(max_length=256)]]


Request = Annotated[
    Union[StatusReq, PoliciesReq, UseReq, EngageReq, HoldReq, LandReq, ReleaseReq, SetReq, VehicleReq],
    Field(discriminator="cmd"),
]
COMMANDS = ("status", "policies", "use", "engage", "hold", "land", "release", "set", "vehicle")
_REQUEST = TypeAdapter(Request)


_INTERNAL_ERROR = b'{"ok": false, "error": "internal error"}'


class RequestError(ValueError):
    """A request that is refused before the handler; str() is the error sent back."""


class UnexpectedRequestError(RequestError):
    """A request on which the parser itself failed (a bug, or an input nobody foresaw): refused like
    any bad request, and counted and logged by the server."""


def _reject_constant(name: str):
    raise RequestError(f"{name} is not valid JSON")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    """json's object_pairs_hook: {"cmd": "status", "cmd": "engage"} would otherwise be the last key's."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        duplicate = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise RequestError(f"duplicate key {duplicate!r} in a JSON object")
    return obj


SET_VALUE_TYPES = "true or false, a finite number or a string of at most 256 characters"


def _shown_value(value: Any) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "infinity" if value > 0 else "-infinity"
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _nesting(raw: bytes) -> int:
    """How deep the JSON arrays and objects in raw nest (brackets inside strings do not count)."""
    if raw.count(b"[") + raw.count(b"{") <= MAX_DEPTH:
        return 0  # cannot be deeper than the guard; the common case costs two counts
    depth = deepest = 0
    in_string = escaped = False
    for byte in raw:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):
            depth += 1
            deepest = max(deepest, depth)
        elif byte in (0x5D, 0x7D):
            depth -= 1
    return deepest


def parse_request(raw: bytes) -> dict:
    """Validate one request message; returns the normalised request or raises RequestError (and
    nothing else: whatever the bytes, any other exception is turned into a RequestError)."""
    try:
        return _parse(raw)
    except RequestError:
        raise
    except Exception as exc:  # noqa: BLE001 - the boundary: no input may raise anything else
        raise UnexpectedRequestError(f"request not understood ({type(exc).__name__}: {str(exc)[:100]})") from exc


def _parse(raw: bytes) -> dict:
    if not isinstance(raw, (bytes, bytearray, memoryview)):
        raise RequestError(f"a request is bytes, got {type(raw).__name__}")
    raw = bytes(raw)
    if len(raw) > MAX_REQUEST:
        raise RequestError(f"request too large ({len(raw)} bytes, limit {MAX_REQUEST})")
    if _nesting(raw) > MAX_DEPTH:
        raise RequestError(f"request nested too deep (limit {MAX_DEPTH} levels)")
    try:
        data = json.loads(raw, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)
    except RequestError:
        raise
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise RequestError(f"not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise RequestError(f"a request is a JSON object, got {type(data).__name__}")
    if "cmd" not in data:
        raise RequestError(f"missing 'cmd'; one of {', '.join(COMMANDS)}")
    if not isinstance(data["cmd"], str) or data["cmd"] not in COMMANDS:
        raise RequestError(f"unknown command {data['cmd']!r}; one of {', '.join(COMMANDS)}")
    try:
        return _REQUEST.validate_python(data).model_dump()
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"][1:])  # drop the union tag
        if err["type"] == "extra_forbidden":
            raise RequestError(f"{data['cmd']}: unexpected argument {loc!r}") from None
        if err["type"] == "missing":
            raise RequestError(f"{data['cmd']}: missing argument {loc!r}") from None
        if data["cmd"] == "set" and loc.partition(".")[0] == "value":  # the union's own error names a member
            param = data.get("param")
            name = repr(param) if isinstance(param, str) and len(param) <= 64 else "the parameter"
            raise RequestError(f"set: value for {name} must be {SET_VALUE_TYPES}, "
                               f"got {_shown_value(data['value'])}") from None
        raise RequestError(f"{data['cmd']}: {loc}: {err['msg']}") from None


# -- JSON out -----------------------------------------------------------------------------------


def to_json(obj: Any) -> bytes:
    return dumps(obj)


def error(message: str) -> dict:
    return {"ok": False, "error": message}


# -- CURVE --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CurveClientKeys:
    """What a client needs: the server's public key and its own key pair (zmq.auth certificate files)."""

    server_public: bytes
    public: bytes
    secret: bytes

    @classmethod
    def load(cls, server_key_file: str | Path, client_secret_file: str | Path) -> "CurveClientKeys":
        server_public, _ = zmq.auth.load_certificate(str(server_key_file))
        public, secret = zmq.auth.load_certificate(str(client_secret_file))
        if secret is None:
            raise ValueError(f"{client_secret_file} holds no secret key (use the .key_secret file)")
        return cls(server_public, public, secret)

    @classmethod
    def from_dir(cls, keys_dir: str | Path, client: str = "client") -> "CurveClientKeys":
        """The layout `follower console keys --out DIR` writes."""
        d = Path(keys_dir)
        return cls.load(d / "server.key", d / f"{client}.key_secret")

    def apply(self, sock: zmq.Socket) -> None:
        sock.curve_serverkey = self.server_public
        sock.curve_publickey = self.public
        sock.curve_secretkey = self.secret


def create_keys(out_dir: str | Path, client: str = "client", force: bool = False) -> dict[str, Path]:
    """Server and client CURVE key pairs in out_dir, the client's public key authorized in
    out_dir/authorized. An existing server key is kept unless force (its clients would lose access)."""
    if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", client) is None:
        raise ValueError(f"client name {client!r}: use letters, digits, - and _")
    if client == "server":
        raise ValueError("the client cannot be called 'server'")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    authorized = out / "authorized"
    authorized.mkdir(exist_ok=True)
    paths: dict[str, Path] = {}
    server_secret = out / "server.key_secret"
    if force or not server_secret.exists():
        zmq.auth.create_certificates(str(out), "server")
    paths["server_public"], paths["server_secret"] = out / "server.key", server_secret
    pub, sec = zmq.auth.create_certificates(str(out), client)
    shutil.copy(pub, authorized / Path(pub).name)
    paths["client_public"], paths["client_secret"] = Path(pub), Path(sec)
    paths["authorized"] = authorized
    for p in out.glob("*.key_secret"):
        p.chmod(0o600)
    return paths


# -- where the console listens -------------------------------------------------------------------

COMMAND_SOCKET = "console.sock"
STATUS_SOCKET = "status.sock"
SYSTEMD_RUNTIME_DIR = Path("/run/follower")  # systemd/follower.service's RuntimeDirectory=follower
SOCKET_MODE = 0o660  # the daemon's user and group; the folder's mode keeps everyone else out as well


def runtime_dir(environ=None, *, create: bool = True) -> Path:
    """The folder of the daemon's console sockets: $RUNTIME_DIRECTORY (systemd makes it, with the unit's
    RuntimeDirectoryMode and group), else $XDG_RUNTIME_DIR/follower, else /tmp/follower-<uid>. The last
    two are made 0700 and refused (OSError) unless they are this user's own folders that nobody else
    can write to: a folder someone else made could hand our socket to them."""
    env = os.environ if environ is None else environ
    if env.get("RUNTIME_DIRECTORY"):
        return Path(env["RUNTIME_DIRECTORY"].split(":")[0])
    base = env.get("XDG_RUNTIME_DIR")
    folder = Path(base) / "follower" if base else Path("/tmp") / f"follower-{os.getuid()}"
    if create:
        try:
            folder.mkdir(mode=0o700)
        except FileExistsError:
            pass
        info = os.lstat(folder)
        if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o022:
            raise OSError(errno.EACCES, f"{folder} is not a folder of this user's that only it can write to; "
                                        "remove it, or set console.command and console.status")
    return folder


def default_endpoints(environ=None, *, create: bool = True) -> tuple[str, str]:
    """The daemon's (command, status) endpoints when the config leaves them unset."""
    folder = runtime_dir(environ, create=create)
    return f"ipc://{folder / COMMAND_SOCKET}", f"ipc://{folder / STATUS_SOCKET}"


def find_endpoints(environ=None) -> tuple[str, str]:
    """For a client without a config that names them: the endpoints of the daemon started with this
    environment where its socket exists, else systemd's under /run/follower where that folder exists
    (whether or not this user may enter it: the client then says so), else the daemon's defaults."""
    own = default_endpoints(environ, create=False)
    if os.path.exists(socket_path(own[0])) or not SYSTEMD_RUNTIME_DIR.is_dir():
        return own
    return f"ipc://{SYSTEMD_RUNTIME_DIR / COMMAND_SOCKET}", f"ipc://{SYSTEMD_RUNTIME_DIR / STATUS_SOCKET}"


def socket_path(endpoint: str) -> str | None:
    """The socket file of an ipc:// endpoint (None for others, and for the abstract ipc://@NAME)."""
    if endpoint.startswith("ipc://") and not endpoint.startswith("ipc://@"):
        return endpoint[len("ipc://"):]
    return None


def _refuse_if_listening(path: str, endpoint: str) -> None:
    """libzmq replaces an existing socket file on bind, which would silently take a running daemon's
    console from it: refuse when something answers there (a leftover file is replaced)."""
    if not os.path.exists(path):
        return
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(path)
    except OSError:
        return  # nobody listens: a leftover of a daemon that died
    finally:
        probe.close()
    raise OSError(errno.EADDRINUSE, f"cannot bind the console to {endpoint}: another process listens there")


# -- server -------------------------------------------------------------------------------------


class ConsoleServer:
    """Binds config.command (REP) and config.status (PUB); see the module docstring. A bind that
    fails (port taken, bad address) raises OSError naming the endpoint.

    `handler(request: dict) -> dict` is called with a validated request; its dict is the reply
    ("ok": true is added when it does not say).
    """

    def __init__(self, config, handler: Callable[[dict], dict], *, context: zmq.Context | None = None) -> None:
        self._own_context = context is None
        self.context = context or zmq.Context()
        self.handler = handler
        self.auth = None
        self._next_status = -math.inf
        self.errors = 0  # unexpected exceptions caught at the boundary (logged); the tick went on
        self.rep = self.pub = None
        self._socket_files: list[str] = []  # ipc:// files this server bound, removed on close
        try:
            curve = config.curve_secret_key is not None
            if curve:
                from zmq.auth.thread import ThreadAuthenticator

                if config.curve_authorized_keys is None:
                    raise ValueError("console.curve_secret_key needs console.curve_authorized_keys")
                public, secret = zmq.auth.load_certificate(str(config.curve_secret_key))
                if secret is None:
                    raise ValueError(f"{config.curve_secret_key} holds no secret key")
                # The authenticator must run before the first connection arrives, so before bind.
                self.auth = ThreadAuthenticator(self.context, log=logging.getLogger(__name__ + ".auth"))
                self.auth.start()
                self.auth.configure_curve(domain="*", location=str(config.curve_authorized_keys))
            command, status = config.command, config.status
            if command is None or status is None:
                default_command, default_status = default_endpoints()
                command, status = command or default_command, status or default_status
            self.rep = self._socket(zmq.REP, curve and (public, secret))
            self.rep.setsockopt(zmq.MAXMSGSIZE, MAX_WIRE)
            self._bind(self.rep, command)
            self.pub = self._socket(zmq.PUB, curve and (public, secret))
            self.pub.setsockopt(zmq.SNDHWM, 50)  # a slow subscriber loses status, never stalls us
            self.pub.setsockopt(zmq.MAXMSGSIZE, 1024)  # subscribers send only subscriptions
            self._bind(self.pub, status)
        except BaseException:
            self.close()
            raise
        self.command_endpoint = self.rep.getsockopt_string(zmq.LAST_ENDPOINT)
        self.status_endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)

    def _bind(self, sock: zmq.Socket, endpoint: str, *, ours: bool = False) -> None:
        """Bind, as OSError on failure; an ipc:// socket file gets SOCKET_MODE. `ours`: the endpoint is
        this server's own (a reset), so what listens there is no other daemon."""
        path = socket_path(endpoint)
        if path is not None and not ours:
            _refuse_if_listening(path, endpoint)
        # The socket file is born 0660 (bind creates it in this thread): never open to others, not even
        # for the moment before a chmod.
        previous = os.umask(0o117) if path is not None else None
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:  # as OSError, so "port taken" is handled like any socket error
            raise OSError(exc.errno, f"cannot bind the console to {endpoint}: {exc.strerror}") from exc
        finally:
            if previous is not None:
                os.umask(previous)
        if path is not None:
            os.chmod(path, SOCKET_MODE)
            if path not in self._socket_files:
                self._socket_files.append(path)

    def _socket(self, kind: int, keys) -> zmq.Socket:
        sock = self.context.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        if keys:
            sock.curve_publickey, sock.curve_secretkey = keys
            sock.curve_server = True
        return sock

    # -- commands --

    def poll(self, timeout_ms: int = 0) -> int:
        """Serve the waiting requests (at most MAX_PER_POLL); returns how many. Waits up to
        timeout_ms for the first one (0: never blocks). Never raises: a failure is logged and
        counted in `errors`, and the request still gets an error reply where the socket allows."""
        served = 0
        try:
            if timeout_ms and not self.rep.poll(timeout_ms, zmq.POLLIN):
                return 0
        except Exception:  # noqa: BLE001
            self._failed("console poll failed")
            return 0
        while served < MAX_PER_POLL:
            try:
                frames = self.rep.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            except Exception:  # noqa: BLE001 - e.g. a socket in a bad state: try again next tick
                self._failed("console receive failed")
                break
            try:
                answer = self._answer(frames)
            except Exception:  # noqa: BLE001 - _answer catches its own; this is the backstop
                self._failed("console answer failed")
                answer = _INTERNAL_ERROR
            try:
                self.rep.send(answer, zmq.NOBLOCK)
            except Exception:  # noqa: BLE001 - a REP socket that could not answer is reset below
                self._failed("console reply failed")
                self._reset_rep()
                break
            served += 1
        return served

    def _failed(self, what: str) -> None:
        self.errors += 1
        # The first few with a traceback, then one line every 100th: a flood must not flood the journal.
        if self.errors <= 5:
            log.exception("%s (%d so far); the tick goes on", what, self.errors)
        elif self.errors % 100 == 0:
            log.error("%s (%d so far); the tick goes on", what, self.errors)

    def _reset_rep(self) -> None:
        """A REP socket stuck between receive and send: a fresh one on the same endpoint."""
        try:
            endpoint, opts = self.command_endpoint, (zmq.MAXMSGSIZE, MAX_WIRE)
            keys = None
            if self.rep.curve_server:
                keys = (self.rep.curve_publickey, self.rep.curve_secretkey)
            self.rep.close(linger=0)
            self.rep = self._socket(zmq.REP, keys)
            self.rep.setsockopt(*opts)
            self._bind(self.rep, endpoint, ours=True)
        except Exception:  # noqa: BLE001
            self.errors += 1
            log.exception("console command socket could not be reset")

    def _answer(self, frames: list[bytes]) -> bytes:
        if len(frames) != 1:
            return to_json(error(f"a request is one message frame, got {len(frames)}"))
        try:
            request = parse_request(frames[0])
        except UnexpectedRequestError as exc:
            self._failed(f"console parser failed on {frames[0][:100]!r}")
            return to_json(error(str(exc)))
        except RequestError as exc:
            return to_json(error(str(exc)))
        except Exception as exc:  # noqa: BLE001 - parse_request raises nothing else; belt and braces
            self._failed("console parser failed")
            return to_json(error(f"internal error: {type(exc).__name__}"))
        try:
            reply = self.handler(request)
            if not isinstance(reply, dict):
                raise TypeError(f"handler returned {type(reply).__name__}, not a dict")
            reply = {"ok": True, **reply} if "ok" not in reply else reply
            return to_json(reply)
        except Exception as exc:  # the client must get an answer, whatever the handler did
            self._failed(f"console handler failed on {str(request)[:200]}")
            return to_json(error(f"internal error: {type(exc).__name__}: {str(exc)[:200]}"))

    # -- status --

    def publish(self, status: dict) -> bool:
        """Send one status message now; False if it was dropped (no subscriber room)."""
        try:
            self.pub.send_multipart([STATUS_TOPIC, to_json(status)], zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False
        except Exception:  # noqa: BLE001 - status is best effort; the tick goes on
            self._failed("status publish failed")
            return False

    def publish_if_due(self, now: float, make_status: Callable[[], dict]) -> bool:
        """Publish make_status() if STATUS_PERIOD has passed since the last one (call every tick)."""
        if now < self._next_status:
            return False
        # Next slot from the schedule, not from now, so 30 Hz ticks give 10 Hz on average; after a
        # stall (or the first time) start afresh rather than sending a burst.
        self._next_status += STATUS_PERIOD
        if self._next_status <= now:
            self._next_status = now + STATUS_PERIOD
        try:
            status = make_status()
        except Exception:  # noqa: BLE001 - a status that cannot be made is skipped, not fatal
            self._failed("status could not be made")
            return False
        self.publish(status)
        return True

    def close(self) -> None:
        for sock in (self.rep, self.pub):
            if sock is not None:
                sock.close(linger=0)
        if self.auth is not None:
            self.auth.stop()
            self.auth = None
        for path in self._socket_files:  # libzmq leaves them behind; `follower console` would find them
            with contextlib.suppress(OSError):
                os.unlink(path)
        self._socket_files = []
        if self._own_context:
            self.context.term()

    def __enter__(self) -> "ConsoleServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- client -------------------------------------------------------------------------------------


class ConsoleTimeout(Exception):
    pass


class ConsoleClient:
    """Request/reply to a ConsoleServer. A timeout raises ConsoleTimeout and resets the socket."""

    def __init__(self, endpoint: str, timeout: float = 2.0, curve: CurveClientKeys | None = None,
                 *, context: zmq.Context | None = None) -> None:
        self.endpoint = endpoint
        self.timeout = timeout
        self.curve = curve
        self._own_context = context is None
        self.context = context or zmq.Context()
        self._sock: zmq.Socket | None = None

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            sock = self.context.socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            if self.curve:
                self.curve.apply(sock)
            sock.connect(self.endpoint)
            self._sock = sock
        return self._sock

    def request_raw(self, payload: bytes) -> dict:
        sock = self._socket()
        sock.send(payload)
        if not sock.poll(int(self.timeout * 1000), zmq.POLLIN):
            sock.close(linger=0)
            self._sock = None
            raise ConsoleTimeout(f"no reply from {self.endpoint} within {self.timeout:g} s ({self._why_silent()})")
        return json.loads(sock.recv())

    def request(self, request: dict) -> dict:
        return self.request_raw(json.dumps(request).encode())

    def _why_silent(self) -> str:
        # libzmq retries a refused ipc:// connect silently; the file's permissions say why.
        path = socket_path(self.endpoint)
        try:
            denied = path is not None and os.stat(path) is not None and not os.access(path, os.W_OK)
        except PermissionError:  # its folder is closed to us
            denied = True
        except OSError:  # no such file: no daemon there
            denied = False
        if denied:
            return (f"permission denied on {path}: the console is for the daemon's user and group; "
                    "ask for membership of that group")
        return "is the daemon running?"

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None
        if self._own_context:
            self.context.term()

    def __enter__(self) -> "ConsoleClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class StatusWatcher:
    """Subscribes to the status stream; `next(timeout)` returns one status dict or None."""

    def __init__(self, endpoint: str, curve: CurveClientKeys | None = None, *, context: zmq.Context | None = None) -> None:
        self._own_context = context is None
        self.context = context or zmq.Context()
        self.sock = self.context.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        if curve:
            curve.apply(self.sock)
        self.sock.setsockopt(zmq.SUBSCRIBE, STATUS_TOPIC)
        self.sock.connect(endpoint)
        self.endpoint = endpoint

    def next(self, timeout: float) -> dict | None:
        if not self.sock.poll(int(timeout * 1000), zmq.POLLIN):
            return None
        frames = self.sock.recv_multipart()
        return json.loads(frames[-1])

    def close(self) -> None:
        self.sock.close(linger=0)
        if self._own_context:
            self.context.term()

    def __enter__(self) -> "StatusWatcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
