"""The camera faults of test_camera_faults.py on the Bebop, whose camera is H.264 RTP to the daemon's UDP
port described by an SDP file: black and corrupt frames, the sender stopped (SIGSTOP: no packets) and
killed and restarted (a new RTP session on the same port). Same assertions, from what the Bebop
received: hover (PCMD flag 0) within the stale-frame limit plus a margin, the policy again only a
hold-off after the video is back. Its own module, so that the ArduPilot flight of the other one has
ended before this one starts (two flights at once would load a 2-core machine twice over)."""

from __future__ import annotations

import pytest

from tests.hil.test_camera_faults import CASES, fly, fly_through

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flying_bebop(tmp_path_factory, request):
    """A Bebop flown by A1 through the daemon, for the whole module."""
    yield from fly(tmp_path_factory, request, "bebop")


@pytest.mark.parametrize("case", ["black", "corrupt-grey", "freeze", "kill"])
def test_a_fault_on_the_bebops_rtp_camera_hovers_it_until_the_video_is_back_for_the_hold_off(flying_bebop, case):
    fault, args, expected = CASES[case]
    figures = fly_through(flying_bebop, fault, args, expected)
    assert figures["to_hover_ms"] > 0
