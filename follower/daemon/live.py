"""The live view: the flight log's channels, streamed to Foxglove as the daemon flies.

A Foxglove WebSocket server (foxglove-sdk, protocol "foxglove.websocket.v1") on `[live] host:port`,
loopback by default: it has no authentication, and whoever reaches it sees the camera. It carries
exactly the channels of follower.daemon.topics with the same schemas as the MCAP flight log (/tick
with state, faults and link health, /transition, /frame, /annotations: the estimated head and the
command over the frame), so a Foxglove layout made for a log opens the live view and back.

The daemon writes to it through an Outlet like the flight log: the tick never waits for it, and a
failure is logged once and counted in the status. The SDK keeps a bounded backlog per client and
drops the oldest messages for a client that reads too slowly.
"""

from __future__ import annotations

import logging

from follower.daemon.topics import SCHEMAS, schema_bytes, topics

log = logging.getLogger("follower.daemon")


class LiveView:
    """The sink of the live view's outlet. Starting it binds the server: OSError if it cannot."""

    def __init__(self, config, *, name: str = "follower") -> None:
        import foxglove

        self.topics = topics(frames=True)
        self._context = foxglove.Context()  # ours alone: nothing else logged in this process leaks in
        try:
            self._server = foxglove.start_server(name=name, host=config.host, port=config.port, context=self._context)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type for a bind that fails
            raise OSError(f"cannot start the live view on {config.host}:{config.port}: {exc}") from None
        self.port = self._server.port
        self.url = f"ws://{config.host}:{self.port}"
        self._channels = {
            topic: foxglove.Channel(topic, message_encoding="json", context=self._context,
                                    schema=foxglove.Schema(name=SCHEMAS[topic]["title"], encoding="jsonschema",
                                                           data=schema_bytes(topic)))
            for topic in self.topics
        }
        self._stopped = False
        log.info("live view on %s (Foxglove: Open connection, Foxglove WebSocket)", self.url)

    def write(self, messages: list[tuple[str, bytes]], log_time_ns: int) -> None:
        for topic, data in messages:
            channel = self._channels.get(topic)
            if channel is not None:
                channel.log(data, log_time=int(log_time_ns))

    def close(self) -> None:
        if not self._stopped:
            self._stopped = True
            self._server.stop()

    def abandon(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - stopping a server that failed may fail too
            pass
