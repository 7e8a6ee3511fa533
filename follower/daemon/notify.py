"""sd_notify: tell systemd that the daemon is ready, what it is doing, and that its tick is alive.

The protocol is a datagram of newline-separated KEY=VALUE lines sent to the unix socket named by
NOTIFY_SOCKET (a path, or '@name' for the abstract namespace). With NOTIFY_SOCKET unset (not under
systemd, or Type= is not notify) every call is a no-op that returns False. A failed send (or any
other failure in notify: a bad address, a value whose str() raises) is counted, logged once and
never raised: losing a notification must not take the flight down with it (a missed
WATCHDOG=1 gets the daemon restarted by systemd, which is the intended outcome of a dead tick).

    notifier = Notifier.from_env()
    notifier.ready("passive, policy a1")
    ...every healthy tick, at most every notifier.watchdog_period s: notifier.watchdog()
    notifier.stopping()
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


def watchdog_interval(environ: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """WATCHDOG_USEC in seconds, or None when no watchdog is asked of this process (unset, invalid,
    zero, or WATCHDOG_PID names another process)."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    target = env.get("WATCHDOG_PID")
    if target:
        try:
            if int(target) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


def _address(name: str) -> str:
    # '@' marks the abstract namespace, which the socket API spells with a leading NUL byte.
    return "\0" + name[1:] if name.startswith("@") else name


class Notifier:
    def __init__(self, address: str | None, watchdog_interval: float | None = None) -> None:
        self.address = address or None
        self.watchdog_interval = watchdog_interval
        self._sock: socket.socket | None = None
        self._warned = False
        self.errors = 0  # failed notifications (logged once)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Notifier":
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET"), watchdog_interval(env))

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def watchdog_period(self) -> float | None:
        """How often to ping: half the interval, as sd_watchdog_enabled(3) recommends."""
        return None if self.watchdog_interval is None else self.watchdog_interval / 2.0

    def notify(self, **fields: object) -> bool:
        """Send KEY=VALUE lines (keys are upper-cased); True if the datagram went out."""
        if self.address is None:
            return False
        try:
            lines = []
            for key, value in fields.items():
                text = str(value).replace("\n", " ")  # a newline would start a new assignment
                lines.append(f"{key.upper()}={text}")
            # Lone surrogates (from a reason that came off the wire) must not raise UnicodeEncodeError.
            datagram = "\n".join(lines).encode("utf-8", "replace")
            if self._sock is None:
                # Non-blocking: if the receiver stops reading, a full queue must drop our message,
                # not block the tick that sends it (a blocked tick would also starve SIGTERM).
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
            self._sock.sendto(datagram, _address(self.address))
            return True
        except Exception as exc:  # noqa: BLE001 - OSError, a bad address, a value whose str() raises
            self.errors += 1
            if not self._warned:
                log.warning("sd_notify to %r failed: %s: %s", self.address, type(exc).__name__, exc)
                self._warned = True
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify(READY=1, **({"STATUS": status} if status is not None else {}))

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        return self.notify(STOPPING=1, **({"STATUS": status} if status is not None else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
