"""Vehicle links: MAVLink (ArduPilot, PX4) and ARSDK3 (Bebop 2), each implementing follower.core.io.Link.

Each derives from follower.links.base.LinkBase: one clock, one dead-man, one check of the operator's
vehicle actions, one set of counters, and send() taking a typed follower.core.types.Control.

`open_link(section, clock)` builds the adapter a config's [link] section names. The in-process
simulated link (kind "sim") is part of the simulated world (follower.sim.devices) and is built with its
camera by follower.sim.devices.simulated_world, not here.
"""

from __future__ import annotations

from follower.core.plugins import resolve, table

GROUP = "follower.links"
BUILTIN = {
    "mavlink": "follower.links.mavlink.link:MavlinkLink",
    "bebop": "follower.links.bebop.link:BebopLink",
}


def kinds() -> dict[str, str]:
    return table(BUILTIN, GROUP)


def link_class(kind: str) -> type:
    return resolve(kind, BUILTIN, GROUP, "link")


def open_link(section, clock):
    """The link adapter for a config's [link] section (not connected yet: the daemon runs its run())."""
    return link_class(section.kind)(section, clock)
