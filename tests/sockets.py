"""Free loopback ports for the tests that open real sockets."""

import socket


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that nothing is bound to now (TCP by default, socket.SOCK_DGRAM for UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    """Whether a server could bind 127.0.0.1:`port` now (as servers do, with SO_REUSEADDR: a closed
    connection's TIME_WAIT does not count, a live socket on it does)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True
