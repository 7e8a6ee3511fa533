"""Thin asyncio shells that move MAVLink bytes, addressed by pymavlink's connection strings:

    udpin:HOST:PORT     bind and listen; reply to the vehicle's address (udp:HOST:PORT is the same);
                        a port that cannot be bound (taken) is retried with backoff
    udpout:HOST:PORT    send there and receive its replies
    tcp:HOST:PORT       a client; reconnects with backoff
    /dev/ttyX[,BAUD]    serial, also serial:/dev/ttyX[:BAUD] (default 115200 baud, 8N1, raw)

Receiving runs on the event loop (loop.add_reader); `write` may be called from any thread and never
blocks (a non-blocking write under a lock, with a small bounded backlog for streams), so that the
link's dead-man thread can keep the vehicle safe while the loop is stuck.

`fault` says, in one sentence, why a transport has no connection now (a port taken, a device missing,
a peer refusing); None while it has one or is still trying its first time.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import logging
import math
import os
import socket
import termios
import threading
import tty
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115200
_MAX_READ = 65536
_READS_PER_WAKEUP = 64  # datagrams taken per readiness callback, so a flood cannot starve the loop
_BACKLOG = 65536  # bytes a stream may hold unsent before new messages are dropped
_BACKOFF = (0.25, 5.0)  # s: first and longest wait between reconnection attempts


@dataclass(frozen=True)
class Address:
    kind: str  # udpin | udpout | tcp | serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_address(text: str) -> Address:
    """Raise ValueError with a sentence naming what is wrong."""
    usage = "use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyX[,BAUD] or serial:/dev/ttyX[:BAUD]"
    text = text.strip()
    if text.startswith("/dev/") or text.startswith("serial:"):
        rest = text.removeprefix("serial:")
        sep = ":" if text.startswith("serial:") else ","
        device, _, baud = rest.partition(sep)
        if not device.startswith("/"):
            raise ValueError(f"MAVLink address {text!r}: the serial device must be a path; {usage}")
        return Address("serial", device=device, baud=_baud(text, baud) if baud else DEFAULT_BAUD)
    kind, _, rest = text.partition(":")
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout", "tcp"):
        raise ValueError(f"MAVLink address {text!r}: unknown kind {kind!r}; {usage}")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"MAVLink address {text!r}: needs HOST:PORT with a port in 1-65535; {usage}")
    if not _valid_host(host):
        raise ValueError(f"MAVLink address {text!r}: {host!r} is neither an IPv4 address nor a host name")
    return Address(kind, host=host, port=int(port))


def _baud(text: str, baud: str) -> int:
    if not baud.isdigit() or not hasattr(termios, f"B{baud}"):
        raise ValueError(f"MAVLink address {text!r}: {baud!r} is not a serial speed this system supports")
    return int(baud)


def _valid_host(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).version == 4
    except ValueError:
        labels = host.split(".")
        return all(label and len(label) < 64 and label.replace("-", "").isalnum() for label in labels)


def open_transport(address: Address, on_bytes: Callable[[bytes, bool], bool], on_connect: Callable[[], None],
                   *, peer_timeout: float = 1.5):
    """The transport for `address`. on_bytes(data, datagram) and on_connect() are called on the loop;
    on_bytes says whether the data held a valid message from the vehicle. `peer_timeout` (udpin): how
    long the vehicle's address stays fixed after its last valid datagram."""
    if address.kind in ("udpin", "udpout"):
        return UdpTransport(address, on_bytes, on_connect, peer_timeout)
    return {"tcp": TcpTransport, "serial": SerialTransport}[address.kind](address, on_bytes, on_connect)


class _Transport:
    def __init__(self, address: Address, on_bytes, on_connect):
        self.address = address
        self.on_bytes = on_bytes
        self.on_connect = on_connect
        self.connected = False
        self.reconnects = 0
        self.write_drops = 0  # messages not sent: no peer yet, not connected, or the backlog was full
        self.fault: str | None = None
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    def counters(self) -> dict:
        return {"transport": str(self.address), "reconnects": self.reconnects, "write_drops": self.write_drops,
                "fault": self.fault}

    def close(self) -> None:
        self._closed.set()

    async def _sleep(self, seconds: float) -> None:
        end = self._loop.time() + seconds
        while not self._closed.is_set() and self._loop.time() < end:
            await asyncio.sleep(min(0.1, end - self._loop.time()))

    def _failed(self, fault: str, delay: float) -> None:
        """Record why we have no connection; the journal gets one line per new reason, not one per try."""
        if fault != self.fault:
            log.warning("%s; retrying with backoff (%.2g s, then up to %.2g s)", fault, delay, _BACKOFF[1])
        self.fault = fault


async def _resolve(host: str, port: int, kind: int) -> tuple[str, int]:
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, family=socket.AF_INET, type=kind)
    return infos[0][4]


class UdpTransport(_Transport):
    """udpin binds HOST:PORT and answers the vehicle: the sender of the first datagram that held a valid
    message from it (on_bytes said so). While that peer is heard from (within `peer_timeout` seconds),
    datagrams from any other address are spoofed: counted and dropped unread, so that they can neither
    redirect our replies nor reach the codec. A peer silent for longer is forgotten at the next valid
    datagram from elsewhere, so that a process that spoke first cannot keep the vehicle out for good.
    udpout connects to HOST:PORT (the system picks our local address and port, and only that peer's
    datagrams reach us)."""

    def __init__(self, address, on_bytes, on_connect, peer_timeout: float = 1.5):
        super().__init__(address, on_bytes, on_connect)
        self.peer_timeout = peer_timeout
        self.spoofed = 0  # udpin: datagrams from an address other than the vehicle's, dropped unread
        self.peer_moves = 0  # udpin: times a silent peer was replaced
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._peer_heard = -math.inf  # loop time of the peer's last valid datagram

    def counters(self) -> dict:
        peer = f"{self._peer[0]}:{self._peer[1]}" if self._peer and self.address.kind == "udpin" else None
        return {**super().counters(), "peer": peer, "spoofed": self.spoofed, "peer_moves": self.peer_moves}

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        delay = _BACKOFF[0]
        while not self._closed.is_set():
            try:
                sock = await self._open()
                break
            except OSError as exc:
                self._failed(f"MAVLink {self.address}: cannot {self._verb()}: {exc.strerror or exc}", delay)
                await self._sleep(delay)
                delay = min(2.0 * delay, _BACKOFF[1])
        else:
            return
        if self.fault is not None:
            log.info("MAVLink %s: %s now", self.address, "bound" if self.address.kind == "udpin" else "open")
        self.fault = None
        self._sock = sock
        self._loop.add_reader(sock.fileno(), self._readable)
        self.connected = True
        self.on_connect()
        try:
            while not self._closed.is_set():
                await asyncio.sleep(0.1)
        finally:
            self._shut()

    def _verb(self) -> str:
        return "bind" if self.address.kind == "udpin" else "connect"

    async def _open(self) -> socket.socket:
        try:
            target = await _resolve(self.address.host, self.address.port, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise OSError(errno.EHOSTUNREACH, f"cannot resolve {self.address.host!r} ({exc.strerror})") from None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            if self.address.kind == "udpin":
                sock.bind(target)
            else:
                sock.connect(target)
                self._peer = target
        except OSError:
            sock.close()
            raise
        return sock

    def _readable(self) -> None:
        for _ in range(_READS_PER_WAKEUP):
            try:
                data, sender = self._sock.recvfrom(_MAX_READ)
            except OSError:  # nothing left, or an ICMP port unreachable reported on a connected socket
                return
            if self.address.kind != "udpin":
                self.on_bytes(data, True)
                continue
            now = self._loop.time()
            peer = self._peer
            if peer is not None and sender != peer and now - self._peer_heard <= self.peer_timeout:
                self.spoofed += 1
                if self.spoofed == 1:
                    log.warning("MAVLink %s: ignoring datagrams from %s:%d: the vehicle is at %s:%d",
                                self.address, *sender, *peer)
                continue
            if not self.on_bytes(data, True):
                continue
            if sender != peer:
                if peer is not None:
                    self.peer_moves += 1
                    log.warning("MAVLink %s: the vehicle at %s:%d was silent for %.1f s; it is now at %s:%d",
                                self.address, *peer, now - self._peer_heard, *sender)
                with self._lock:
                    self._peer = sender
            self._peer_heard = now

    def write(self, data: bytes) -> bool:
        with self._lock:
            sock, peer = self._sock, self._peer
            if sock is None or peer is None:
                self.write_drops += 1
                return False
            try:
                if self.address.kind == "udpin":
                    sock.sendto(data, peer)
                else:
                    sock.send(data)
                return True
            except OSError:
                self.write_drops += 1
                return False

    def flush(self) -> None:
        """Datagrams are never held back."""

    def _shut(self) -> None:
        with self._lock:
            sock, self._sock = self._sock, None
            self.connected = False
        if sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(sock.fileno())
            sock.close()

    def close(self) -> None:
        super().close()
        self._shut()


class _StreamTransport(_Transport, ABC):
    """A byte stream (TCP, serial): (re)open with backoff, read on the loop, write with a small backlog."""

    def __init__(self, address, on_bytes, on_connect):
        super().__init__(address, on_bytes, on_connect)
        self._fd: int | None = None
        self._backlog = bytearray()
        self._lost: asyncio.Event | None = None

    @abstractmethod
    async def _open(self) -> int:
        """A non-blocking file descriptor, connected."""

    @abstractmethod
    def _read(self, fd: int) -> bytes: ...

    @abstractmethod
    def _send(self, fd: int, data: bytes | bytearray) -> int: ...

    @abstractmethod
    def _release(self, fd: int) -> None: ...

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        delay = _BACKOFF[0]
        first = True
        try:
            while not self._closed.is_set():
                try:
                    fd = await self._open()
                except (OSError, asyncio.TimeoutError) as exc:
                    self._failed(f"MAVLink {self.address}: cannot open: {exc or type(exc).__name__}", delay)
                    await self._sleep(delay)
                    delay = min(2.0 * delay, _BACKOFF[1])
                    continue
                delay = _BACKOFF[0]
                self.fault = None
                if not first:
                    self.reconnects += 1
                first = False
                self._lost = asyncio.Event()
                with self._lock:
                    self._fd, self.connected = fd, True
                    self._backlog.clear()
                self._loop.add_reader(fd, self._readable)
                self.on_connect()
                await self._lost.wait()
                self._drop()
                if not self._closed.is_set():
                    await self._sleep(delay)
        finally:
            self._drop()

    def _readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = self._read(fd)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.info("%s: read failed (%s)", self.address, exc)
            data = b""
        if not data:  # end of stream: the peer closed, or the device went away
            self._lost.set()
            self._loop.remove_reader(fd)
            return
        self.on_bytes(data, False)

    def write(self, data: bytes) -> bool:
        with self._lock:
            if self._fd is None or len(self._backlog) + len(data) > _BACKLOG:
                self.write_drops += 1
                return False
            self._backlog += data
            self._flush_locked()
            return True

    def flush(self) -> None:
        """Send what a busy stream held back (the link calls this periodically)."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        while self._backlog and self._fd is not None:
            try:
                sent = self._send(self._fd, self._backlog)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._backlog.clear()
                if self._lost is not None and self._loop is not None:
                    self._loop.call_soon_threadsafe(self._lost.set)
                return
            del self._backlog[:sent]

    def _drop(self) -> None:
        with self._lock:
            fd, self._fd = self._fd, None
            self.connected = False
            self._backlog.clear()
        if fd is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(fd)
            self._release(fd)

    def close(self) -> None:
        super().close()
        if self._lost is not None and self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._lost.set)


class TcpTransport(_StreamTransport):
    CONNECT_TIMEOUT = 3.0

    def __init__(self, address, on_bytes, on_connect):
        super().__init__(address, on_bytes, on_connect)
        self._sock: socket.socket | None = None

    async def _open(self) -> int:
        target = await _resolve(self.address.host, self.address.port, socket.SOCK_STREAM)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        try:
            await asyncio.wait_for(self._loop.sock_connect(sock, target), self.CONNECT_TIMEOUT)
        except BaseException:
            sock.close()
            raise
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        return sock.fileno()

    def _read(self, fd: int) -> bytes:
        return self._sock.recv(_MAX_READ)

    def _send(self, fd: int, data) -> int:
        return self._sock.send(data)

    def _release(self, fd: int) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()


class SerialTransport(_StreamTransport):
    """A serial port (or pseudo-terminal) in raw 8N1 at the address's speed, no flow control."""

    async def _open(self) -> int:
        fd = os.open(self.address.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{self.address.baud}")
            no_flow_control_8n1 = ~(termios.CRTSCTS | termios.CSTOPB | termios.PARENB)
            attrs[2] = (attrs[2] & no_flow_control_8n1) | termios.CLOCAL | termios.CREAD
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (OSError, termios.error) as exc:
            os.close(fd)
            raise OSError(errno.EIO, f"cannot configure {self.address.device}: {exc}") from None
        return fd

    def _read(self, fd: int) -> bytes:
        return os.read(fd, _MAX_READ)

    def _send(self, fd: int, data) -> int:
        return os.write(fd, data)

    def _release(self, fd: int) -> None:
        os.close(fd)
