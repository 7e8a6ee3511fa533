"""The ARDiscovery handshake: before any UDP, the controller opens TCP to the drone (port 44444) and
sends one JSON object; the drone answers with one JSON object followed by a NUL byte and closes.

    controller: {"d2c_port": 43210, "controller_type": "computer", "controller_name": "follower",
                 "arstream2_client_stream_port": 55004, "arstream2_client_control_port": 55005}
    drone:      {"status": 0, "c2d_port": 54321, "arstream_fragment_size": 65000,
                 "arstream_fragment_maximum_number": 4, "arstream_max_ack_interval": -1,
                 "arstream2_server_stream_port": 5004, "arstream2_server_control_port": 5005,
                 "c2d_update_port": 51, "c2d_user_port": 21}\\0

status 0 accepts; anything else refuses (another controller, a busy drone). The JSON codecs are pure
(the simulated Bebop uses them too); `handshake` is the asyncio client with a timeout.
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass

MAX_MESSAGE = 4096  # bytes; both messages are a few hundred


class HandshakeError(Exception):
    """The handshake did not give us a session; str() is one sentence naming the drone's address."""


@dataclass(frozen=True, slots=True)
class HandshakeRequest:
    d2c_port: int
    controller_type: str = "computer"
    controller_name: str = "follower"
    stream_port: int | None = None  # where we receive the drone's H.264 RTP (arstream2 client)
    control_port: int | None = None  # its RTCP

    def encode(self) -> bytes:
        message = {"d2c_port": self.d2c_port, "controller_type": self.controller_type,
                   "controller_name": self.controller_name}
        if self.stream_port is not None:
            message["arstream2_client_stream_port"] = self.stream_port
            message["arstream2_client_control_port"] = self.control_port
        return json.dumps(message).encode()


@dataclass(frozen=True, slots=True)
class HandshakeResponse:
    status: int
    c2d_port: int
    server_stream_port: int | None = None
    server_control_port: int | None = None
    fragment_size: int | None = None
    extra: dict | None = None  # the drone's other keys, as sent

    def encode(self) -> bytes:
        message = {"status": self.status, "c2d_port": self.c2d_port}
        if self.fragment_size is not None:
            message.update(arstream_fragment_size=self.fragment_size, arstream_fragment_maximum_number=4,
                           arstream_max_ack_interval=-1)
        if self.server_stream_port is not None:
            message.update(arstream2_server_stream_port=self.server_stream_port,
                           arstream2_server_control_port=self.server_control_port)
        message.update(self.extra or {})
        return json.dumps(message).encode() + b"\0"


def _json_object(data: bytes, what: str) -> dict:
    text = data.rstrip(b"\0 \r\n\t")
    try:
        message = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} is not JSON ({exc})") from None
    if not isinstance(message, dict):
        raise ValueError(f"{what} is not a JSON object")
    return message


def _port(message: dict, key: str, what: str, *, required: bool) -> int | None:
    value = message.get(key)
    if value is None and not required:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 65536:
        raise ValueError(f"{what}: {key} = {value!r} is not a port")
    return value


def parse_request(data: bytes) -> HandshakeRequest:
    """The controller's message, as the drone reads it; raises ValueError naming what is wrong."""
    message = _json_object(data, "the controller's handshake")
    what = "the controller's handshake"
    stream = _port(message, "arstream2_client_stream_port", what, required=False)
    control = _port(message, "arstream2_client_control_port", what, required=False)
    return HandshakeRequest(
        d2c_port=_port(message, "d2c_port", what, required=True),
        controller_type=str(message.get("controller_type", "")),
        controller_name=str(message.get("controller_name", "")),
        stream_port=stream,
        control_port=control,
    )


def parse_response(data: bytes) -> HandshakeResponse:
    """The drone's answer; raises ValueError naming what is wrong."""
    what = "the drone's handshake answer"
    message = _json_object(data, what)
    status = message.get("status")
    if isinstance(status, bool) or not isinstance(status, int):
        raise ValueError(f"{what} has no integer status")
    known = {"status", "c2d_port", "arstream2_server_stream_port", "arstream2_server_control_port",
             "arstream_fragment_size"}
    return HandshakeResponse(
        status=status,
        c2d_port=_port(message, "c2d_port", what, required=True) if status == 0 else 0,
        server_stream_port=_port(message, "arstream2_server_stream_port", what, required=False),
        server_control_port=_port(message, "arstream2_server_control_port", what, required=False),
        fragment_size=message.get("arstream_fragment_size"),
        extra={k: v for k, v in message.items() if k not in known},
    )


async def handshake(host: str, port: int, request: HandshakeRequest, timeout: float) -> HandshakeResponse:
    """Run the handshake with the drone at host:port and return its answer; raises HandshakeError
    within `timeout` seconds."""
    where = f"Bebop at {host}:{port}"
    try:
        async with asyncio.timeout(timeout):
            reader, writer = await asyncio.open_connection(host, port)
            try:
                writer.write(request.encode())
                await writer.drain()
                data = b""
                while b"\0" not in data and len(data) < MAX_MESSAGE:
                    chunk = await reader.read(MAX_MESSAGE)
                    if not chunk:
                        break
                    data += chunk
            finally:
                writer.close()
    except TimeoutError:
        raise HandshakeError(f"{where}: no handshake answer within {timeout:g} s") from None
    except OSError as exc:
        raise HandshakeError(f"{where}: cannot connect ({exc.strerror or exc})") from None
    if not data:
        raise HandshakeError(f"{where}: closed the connection without answering the handshake")
    try:
        response = parse_response(data.split(b"\0", 1)[0])
    except ValueError as exc:
        raise HandshakeError(f"{where}: {exc}") from None
    if response.status != 0:
        raise HandshakeError(f"{where}: refused the connection (status {response.status}; another controller?)")
    return response
