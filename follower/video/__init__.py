"""Frame sources (RTSP, SDP/RTP), each implementing follower.core.io.FrameSource, and the one
preprocessing function every image goes through (follower.video.preprocess).

`open_camera(section, clock)` builds the source a config's [video] section names. The simulated camera
(kind "sim") is part of the simulated world (follower.sim.devices).
"""

from __future__ import annotations

from follower.core.plugins import resolve, table

GROUP = "follower.video"
BUILTIN = {
    "rtsp": "follower.video.stream:StreamSource",
    "sdp": "follower.video.stream:StreamSource",
}


def kinds() -> dict[str, str]:
    return table(BUILTIN, GROUP)


def camera_class(kind: str) -> type:
    return resolve(kind, BUILTIN, GROUP, "video")


def open_camera(section, clock):
    """The frame source for a config's [video] section (not started yet: the daemon runs its run())."""
    return camera_class(section.kind)(section, clock)
