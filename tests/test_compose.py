"""The composition root: one build() puts every daemon together, and a part that cannot be built is a
BuildError that leaves nothing behind."""

from __future__ import annotations

import asyncio
import socket

import pytest

from follower import testing
from follower.compose import BuildError, Devices, build, mixed_kinds
from follower.config import parse_config
from follower.daemon.clock import VirtualClock
from follower.daemon.console import ConsoleClient
from follower.daemon.flightlog import read_flight
from follower.sim.flight import SimFlight
from follower.sim.render import Renderer
from tests.sockets import free_port

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def config(tmp_path, **sections):
    return parse_config({"policies": {"dir": str(ROOT / "policies"), "load": ["a2"], "active": "a2"},
                         "console": {"command": f"tcp://127.0.0.1:{free_port()}", "status": f"tcp://127.0.0.1:{free_port()}",
                                     "unauthenticated_loopback": True},
                         "log": {"dir": str(tmp_path / "flights"), "frames": False}, **sections})


def test_the_config_alone_builds_the_simulated_daemon_with_its_policies_and_fence(tmp_path, renderer):
    cfg = config(tmp_path, fence={"x": [-1.0, 1.0]})
    parts = build(cfg, VirtualClock(0.0), renderer=renderer)
    assert isinstance(parts.devices.world, SimFlight)
    assert parts.daemon.camera is parts.devices.camera and parts.daemon.link is parts.devices.link
    assert sorted(parts.daemon.policies) == ["a2"] and parts.daemon.active == "a2"
    assert parts.daemon.supervisor.fence == cfg.fence and parts.daemon.supervisor.fence.x == (-1.0, 1.0)
    assert parts.flight_log is None and parts.live is None and parts.console is None and parts.daemon.outlets == {}
    stats = asyncio.run(parts.daemon.fly(1.0, [(0.5, "engage")]))
    assert stats.ticks == 30 and parts.daemon.last.state == "engaged"


def test_a_flight_log_with_metadata_and_a_console_answered_by_the_services(tmp_path):
    cfg = config(tmp_path)
    daemon, _, camera, link = testing.build_daemon()
    parts = build(cfg, daemon.clock, Devices(camera, link), policies={"a2": testing.StillPolicy("a2")},
                  flight_log=True, metadata={"run": {"why": "a test"}}, console=True)
    assert parts.flight_log.path.parent == tmp_path / "flights" and not parts.flight_log.frames
    replies = []

    async def fly():
        flying = asyncio.ensure_future(parts.run(duration=0.6, handle_signals=False))
        await asyncio.sleep(0.3)
        with ConsoleClient(parts.console.command_endpoint, timeout=2.0) as client:
            replies.append(await asyncio.to_thread(client.request, {"cmd": "status"}))
        return await flying

    stats = asyncio.run(fly())
    assert stats.ticks > 5 and "service_errors" in replies[0] and replies[0]["state"] == "passive"
    topics = {topic for topic, _, _ in read_flight(parts.flight_log.path, decode_frames=False)}
    assert "/tick" in topics
    from mcap.reader import make_reader

    with open(parts.flight_log.path, "rb") as f:
        assert {m.name: m.metadata for m in make_reader(f).iter_metadata()}["run"] == {"why": "a test"}


def test_a_camera_and_a_link_of_different_worlds_are_refused(tmp_path):
    cfg = config(tmp_path, video={"kind": "rtsp", "url": "rtsp://127.0.0.1:8554/front"})
    assert "cannot be mixed" in mixed_kinds(cfg)
    with pytest.raises(BuildError, match="cannot be mixed") as info:
        build(cfg, VirtualClock(0.0))
    assert info.value.part == "devices"


def test_policies_that_cannot_be_loaded_are_a_build_error(tmp_path):
    cfg = config(tmp_path, policies={"dir": str(tmp_path), "load": ["a2"], "active": "a2"})
    with pytest.raises(BuildError) as info:
        build(cfg, VirtualClock(0.0), Devices(*testing.build_daemon()[2:]))
    assert info.value.part == "policies" and str(tmp_path) in str(info.value)


def test_a_console_that_cannot_bind_leaves_no_flight_log_behind(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = config(tmp_path, console={"command": f"tcp://127.0.0.1:{taken.getsockname()[1]}",
                                        "status": f"tcp://127.0.0.1:{free_port()}", "unauthenticated_loopback": True})
        daemon, _, camera, link = testing.build_daemon()
        with pytest.raises(BuildError) as info:
            build(cfg, daemon.clock, Devices(camera, link), policies={"a2": testing.StillPolicy("a2")},
                  flight_log=True, console=True)
    assert info.value.part == "console" and "cannot bind the console" in str(info.value)
    assert list((tmp_path / "flights").glob("*.mcap")) == []


def test_a_flight_log_directory_that_cannot_be_written_is_a_build_error(tmp_path):
    (tmp_path / "flights").write_text("a file, not a folder")
    daemon, _, camera, link = testing.build_daemon()
    with pytest.raises(BuildError, match="log.dir .*: cannot write flight logs there") as info:
        build(config(tmp_path), daemon.clock, Devices(camera, link), policies={"a2": testing.StillPolicy("a2")},
              flight_log=True)
    assert info.value.part == "flight log"
