"""A small UDP proxy for link fault injection in the hardware-in-the-loop tests.

    daemon (udpout) --> [front 127.0.0.1:PORT]  proxy  [back, ephemeral] --> vehicle (udpin)

One thread, two sockets, loopback only. Each direction ("up": daemon -> vehicle, "down": vehicle ->
daemon) has its own `Impairment`, switchable while traffic flows: drop a fraction, delay by N ms (plus
jitter), duplicate a fraction, reorder a fraction (held back `reorder_ms` so later datagrams overtake
them), garble a fraction (overwrite a few random bytes in place: the length stays, the checksum breaks),
or blackhole everything. Every datagram is counted by what happened to it, and each one actually
delivered is logged, bounded, as (delivered, direction, bytes, received), both times time.monotonic(),
so that a test can decode what each side really received, when it was sent and when it arrived.

Bounded: at most `max_pending` datagrams wait in the delay queue (more are dropped and counted as
`overflow`), the delivery log keeps the last `log_size`, and the thread ends by itself after
`lifetime_s` even if nobody calls stop().
"""

from __future__ import annotations

import dataclasses
import heapq
import ipaddress
import random
import selectors
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

DIRECTIONS = ("up", "down")  # up: daemon -> vehicle; down: vehicle -> daemon
_MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class Impairment:
    drop: float = 0.0  # fraction of datagrams lost
    delay_ms: float = 0.0  # added to every datagram
    jitter_ms: float = 0.0  # uniform 0..jitter added on top of the delay
    duplicate: float = 0.0  # fraction delivered twice
    reorder: float = 0.0  # fraction held back a further reorder_ms (later ones overtake them)
    reorder_ms: float = 30.0
    garble: float = 0.0  # fraction with `garble_bytes` bytes overwritten at random positions
    garble_bytes: int = 3
    blackhole: bool = False  # nothing gets through

    def __post_init__(self):
        for name in ("drop", "duplicate", "reorder", "garble"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a fraction in 0..1, not {value!r}")
        for name in ("delay_ms", "jitter_ms", "reorder_ms"):
            if not 0.0 <= getattr(self, name) <= 10_000.0:
                raise ValueError(f"{name} must be in 0..10000 ms")


CLEAR = Impairment()


class UdpProxy:
    """Start with `start()` (or as a context manager); `front_port` is where the daemon sends."""

    def __init__(self, vehicle_port: int, *, seed: int = 0, max_pending: int = 4096, log_size: int = 50_000,
                 lifetime_s: float = 300.0, host: str = "127.0.0.1"):
        if not ipaddress.ip_address(host).is_loopback:
            raise ValueError(f"{host}: the proxy serves loopback only")
        self.vehicle = (host, int(vehicle_port))
        self.max_pending = max_pending
        self.lifetime_s = lifetime_s
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._impair = {d: CLEAR for d in DIRECTIONS}
        self.counts = {d: Counter() for d in DIRECTIONS}
        self.log: deque = deque(maxlen=log_size)  # (delivered, direction, bytes, received) of each delivery
        self._pending: list = []  # heap of (due, order, direction, bytes, received)
        self._order = 0
        self._daemon: tuple[str, int] | None = None  # the daemon's address, from its first datagram
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind((host, 0))
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind((host, 0))
        self._back.connect(self.vehicle)
        for s in (self._front, self._back):
            s.setblocking(False)
        self.front_port = self._front.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-proxy", daemon=True)

    # -- control ---------------------------------------------------------------------------------

    def start(self) -> UdpProxy:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def __enter__(self) -> UdpProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def set(self, direction: str = "both", impairment: Impairment | None = None, **fields) -> None:
        """Switch a direction's impairment ("up", "down" or "both"): a whole Impairment, or fields of one
        (`set("both", drop=0.3, delay_ms=50)`; unnamed fields are cleared)."""
        new = impairment if impairment is not None else Impairment(**fields)
        with self._lock:
            for d in (DIRECTIONS if direction == "both" else (direction,)):
                if d not in DIRECTIONS:
                    raise ValueError(f"direction {direction!r}: up, down or both")
                self._impair[d] = new

    def clear(self) -> None:
        self.set("both", CLEAR)

    def impairment(self, direction: str) -> Impairment:
        with self._lock:
            return self._impair[direction]

    def counters(self) -> dict:
        with self._lock:
            return {d: dict(c) for d, c in self.counts.items()} | {"pending": len(self._pending)}

    def delivered(self, direction: str, since: float = -float("inf")) -> list[tuple[float, bytes, float]]:
        """(delivered, datagram, received) of each delivery in `direction` delivered at or after `since`
        (times on time.monotonic()), in the order of delivery."""
        with self._lock:
            return [(t, data, r) for t, d, data, r in self.log if d == direction and t >= since]

    # -- the thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        end = time.monotonic() + self.lifetime_s
        sel = selectors.DefaultSelector()
        sel.register(self._front, selectors.EVENT_READ, "up")
        sel.register(self._back, selectors.EVENT_READ, "down")
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                with self._lock:
                    due = self._pending[0][0] if self._pending else now + 0.05
                for key, _ in sel.select(timeout=max(0.0, min(due - now, 0.05))):
                    self._read(key.fileobj, key.data)
                self._deliver_due()
        finally:
            sel.close()
            self._front.close()
            self._back.close()

    def _read(self, sock: socket.socket, direction: str) -> None:
        for _ in range(256):  # bounded per wake-up, so that a flood cannot starve deliveries
            try:
                data, sender = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from a peer not yet (or no longer) listening
                with self._lock:
                    self.counts[direction]["socket_errors"] += 1
                return
            if direction == "up":
                if sender[0] != self.vehicle[0]:
                    continue
                self._daemon = sender
            self._impose(direction, data)

    def _impose(self, direction: str, data: bytes) -> None:
        now = time.monotonic()
        rng = self._rng
        with self._lock:
            imp, counts = self._impair[direction], self.counts[direction]
            counts["received"] += 1
            if imp.blackhole:
                counts["blackholed"] += 1
                return
            if imp.drop and rng.random() < imp.drop:
                counts["dropped"] += 1
                return
            if imp.garble and rng.random() < imp.garble and data:
                buf = bytearray(data)
                for _ in range(max(1, imp.garble_bytes)):
                    buf[rng.randrange(len(buf))] = rng.randrange(256)
                data = bytes(buf)
                counts["garbled"] += 1
            copies = 2 if imp.duplicate and rng.random() < imp.duplicate else 1
            if copies == 2:
                counts["duplicated"] += 1
            for _ in range(copies):
                delay = imp.delay_ms + (rng.uniform(0.0, imp.jitter_ms) if imp.jitter_ms else 0.0)
                if imp.reorder and rng.random() < imp.reorder:
                    delay += imp.reorder_ms
                    counts["reordered"] += 1
                if len(self._pending) >= self.max_pending:
                    counts["overflow"] += 1
                    continue
                self._order += 1
                heapq.heappush(self._pending, (now + delay / 1000.0, self._order, direction, data, now))

    def _deliver_due(self) -> None:
        while True:
            now = time.monotonic()
            with self._lock:
                if not self._pending or self._pending[0][0] > now:
                    return
                _, _, direction, data, received = heapq.heappop(self._pending)
            if direction == "up":
                ok = self._send(self._back, data, None, direction)
            else:
                ok = self._daemon is not None and self._send(self._front, data, self._daemon, direction)
            with self._lock:
                if ok:
                    self.counts[direction]["forwarded"] += 1
                    self.log.append((time.monotonic(), direction, data, received))
                else:
                    self.counts[direction]["undeliverable"] += 1

    @staticmethod
    def _send(sock, data: bytes, peer, direction: str) -> bool:
        try:
            if peer is None:
                sock.send(data)
            else:
                sock.sendto(data, peer)
            return True
        except OSError:
            return False


def impairment(**fields) -> Impairment:
    """An Impairment with `fields` set (a readable shorthand in tests)."""
    return dataclasses.replace(CLEAR, **fields)
