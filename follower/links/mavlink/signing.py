"""MAVLink 2 signing keys: the key file, and installing its key on the vehicle (SETUP_SIGNING).

A key file holds the 32-byte secret as 64 hexadecimal digits on one line, readable by its owner only
(mode 0600): anyone who can read it can fly the vehicle. `follower mavlink keygen FILE` writes one;
`follower mavlink setup-signing --config C` installs the configured key on the vehicle over the
configured link, then waits for the vehicle's first frame signed with it.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import stat
import time
from pathlib import Path

KEY_DIGITS = 64  # 32 bytes as hexadecimal


def read_key_file(path) -> bytes:
    """The key in `path`; ValueError with one sentence saying what is wrong (the config names the file)."""
    path = Path(path)
    try:
        info = path.stat()
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        raise ValueError(f"no such file (write one with `follower mavlink keygen {path}`)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError("not a regular file")
    if info.st_mode & 0o077:
        raise ValueError(f"mode {stat.S_IMODE(info.st_mode):04o} lets others read it; "
                         f"it must be 0600 (chmod 600 {path})")
    if len(text) != KEY_DIGITS or any(c not in "0123456789abcdefABCDEF" for c in text):
        raise ValueError(f"expected {KEY_DIGITS} hexadecimal digits on one line")
    return bytes.fromhex(text)


def write_key_file(path) -> Path:
    """A new random key in `path` (mode 0600); refuses to overwrite an existing file."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_hex(KEY_DIGITS // 2) + "\n")
    return path


async def install_key(config, key: bytes, *, timeout: float = 10.0, retry: float = 1.0) -> tuple[bool, str]:
    """Send SETUP_SIGNING with `key` to the configured vehicle until it answers with a frame signed with
    it (or `timeout` seconds pass). SETUP_SIGNING itself goes unsigned, as a vehicle without a key
    expects; a vehicle that already has another key refuses it (clear that key on the vehicle first)."""
    from follower.links.mavlink.codec import Codec, mavlink, signing_timestamp
    from follower.links.mavlink.transport import open_transport, parse_address

    vehicle = (config.vehicle_system_id, config.vehicle_component_id)
    stamp = signing_timestamp(time.time())
    plain = Codec(config.system_id, vehicle=vehicle)
    signed = Codec(config.system_id, vehicle=vehicle, key=key, timestamp=stamp)
    heard = {"plain": False, "signed": False}

    def on_bytes(data: bytes, datagram: bool) -> bool:
        ours = [m for m in plain.feed(data, datagram=datagram) if m.get_srcComponent() == vehicle[1]]
        confirmed = [m for m in signed.feed(data, datagram=datagram) if m.get_srcComponent() == vehicle[1]]
        heard["plain"] = heard["plain"] or bool(ours)
        heard["signed"] = heard["signed"] or bool(confirmed)
        return bool(ours or confirmed)

    transport = open_transport(parse_address(config.address), on_bytes, lambda: None,
                               peer_timeout=config.heartbeat_timeout_s)
    task = asyncio.ensure_future(transport.run())
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    next_try = -1.0
    setup = mavlink.MAVLink_setup_signing_message(*vehicle, list(key), stamp)
    heartbeat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                  0, 0, mavlink.MAV_STATE_ACTIVE, 3)
    try:
        while loop.time() < end and not heard["signed"]:
            if task.done():
                task.result()
            if loop.time() >= next_try:
                next_try = loop.time() + retry
                transport.write(plain.encode(heartbeat))  # so that a udpout vehicle learns where we are
                if heard["plain"]:
                    transport.write(plain.encode(setup))
            await asyncio.sleep(0.02)
    finally:
        transport.close()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    where = f"system {vehicle[0]} at {config.address}"
    if heard["signed"]:
        return True, f"signing key installed on {where}: it now signs its frames with it"
    if transport.fault:
        return False, transport.fault
    if not heard["plain"]:
        return False, f"no frame from {where} within {timeout:g} s"
    return False, (f"{where} did not start signing within {timeout:g} s (a vehicle with another key "
                   "refuses SETUP_SIGNING: clear its key first)")
