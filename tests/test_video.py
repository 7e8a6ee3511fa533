"""The network camera (follower.video.stream) against real servers on loopback: GStreamer's RTSP server
(follower/sim/vehicles/camera_sender.py) and an RTP sender described by an SDP file, started, frozen, killed and
restarted as separate processes. Every wait is bounded."""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from follower.config import ConfigError, StreamVideo, parse_config
from follower.core.io import Connection, FrameSource
from follower.core.types import IMAGE_SHAPE
from follower.video.stream import StreamSource, _StreamTime
from tests.sockets import free_port

ROOT = Path(__file__).resolve().parents[1]
SERVER = ROOT / "follower" / "sim" / "vehicles" / "camera_sender.py"
DEBIAN_PYTHON = "/usr/bin/python3"  # python3-gi is not visible from the virtual environment

# Short timeouts so that failures show quickly; the bound on close() follows from them.
FAST = dict(open_timeout_ms=1000, read_timeout_ms=300, lost_after_ms=300, reconnect_min_ms=50, reconnect_max_ms=400)
LATENCY = 0.04
CLOSE_BOUND = 1.0 + 3 * 0.3 + 1.5  # open timeout, or three read timeouts, plus a loaded machine's margin
MARGIN = 1.0


def _gstreamer_missing() -> str:
    """Why the GStreamer fixtures cannot run here, or '' when they can."""
    if not Path(DEBIAN_PYTHON).exists() or shutil.which("gst-launch-1.0") is None:
        return "needs Debian's /usr/bin/python3 and gst-launch-1.0: run scripts/system-deps.sh as root"
    probe = (
        "import gi; gi.require_version('Gst', '1.0'); gi.require_version('GstRtspServer', '1.0');"
        "from gi.repository import Gst, GstRtspServer; Gst.init(None);"
        "assert all(Gst.ElementFactory.find(e) for e in ('x264enc', 'rtph264pay', 'appsrc', 'udpsink', 'rtspsrc',"
        "'sdpdemux', 'rtph264depay', 'avdec_h264', 'appsink'))"
    )
    result = subprocess.run([DEBIAN_PYTHON, "-c", probe], capture_output=True, timeout=30)
    if result.returncode != 0:
        return "GStreamer RTSP server, x264enc or rtph264pay missing: run scripts/system-deps.sh as root"
    return ""


_MISSING = _gstreamer_missing()
needs_gstreamer = pytest.mark.skipif(bool(_MISSING), reason=_MISSING)


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()




def read_line(stream, timeout: float) -> bytes:
    """One line from a child's stdout, or b'' if none came within `timeout`."""
    deadline = time.monotonic() + timeout
    line = b""
    while not line.endswith(b"\n") and (left := deadline - time.monotonic()) > 0:
        if select.select([stream], [], [], left)[0]:
            chunk = os.read(stream.fileno(), 256)
            if not chunk:
                break
            line += chunk
    return line


class Processes:
    """Child processes of one test; all are continued and killed at its end, however it ends."""

    def __init__(self):
        self.children: list[subprocess.Popen] = []

    def rtsp_server(self, *args: str, port: int = 0, feed: bool = False) -> tuple[subprocess.Popen, str]:
        command = [DEBIAN_PYTHON, str(SERVER), "--port", str(port), *args] + (["--stdin"] if feed else [])
        server = self.start(command, stdin=subprocess.PIPE if feed else subprocess.DEVNULL, stdout=subprocess.PIPE)
        line = read_line(server.stdout, timeout=15)
        assert line.startswith(b"ready rtsp://127.0.0.1:"), f"rtsp_server said {line!r} (exit {server.poll()})"
        return server, line.split()[1].decode()

    def start(self, command, **kwargs) -> subprocess.Popen:
        child = subprocess.Popen(command, **kwargs)
        self.children.append(child)
        return child

    def end_all(self):
        for child in self.children:
            if child.poll() is None:
                child.send_signal(signal.SIGCONT)
                child.kill()
            child.wait(timeout=10)
            for pipe in (child.stdin, child.stdout):
                if pipe:
                    pipe.close()


@pytest.fixture
def processes():
    children = Processes()
    yield children
    children.end_all()


@contextlib.asynccontextmanager
async def streaming(kind: str, url: str, close_within: float = CLOSE_BOUND, **settings):
    """A StreamSource running in this loop; on the way out close() must end run() within `close_within`."""
    config = StreamVideo(kind=kind, url=url, latency_ms=LATENCY * 1000, **{**FAST, **settings})
    source = StreamSource(config, MonotonicClock())
    task = asyncio.create_task(source.run())
    try:
        yield source
    finally:
        source.close()
        closed = time.monotonic()
        await asyncio.wait_for(task, close_within)
        source.close()  # idempotent
        assert time.monotonic() - closed < close_within


async def until(source: StreamSource, accept, timeout: float, what: str) -> float:
    """Wait until accept(health) holds; returns how long it took."""
    start = time.monotonic()
    while not accept(health := source.health(time.monotonic())):
        if time.monotonic() - start > timeout:
            raise AssertionError(f"no {what} within {timeout} s: {health.as_dict()}")
        await asyncio.sleep(0.02)
    return time.monotonic() - start


def connected(health):
    return health.connection is Connection.CONNECTED


def lost(health):
    return health.connection is Connection.LOST


async def distinct_frames(source: StreamSource, seconds: float) -> list:
    frames, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        frame = source.latest()
        if frame is not None and (not frames or frame.seq != frames[-1].seq):
            frames.append(frame)
        await asyncio.sleep(0.005)
    return frames


class Feeder:
    """Writes raw BGR frames of `picture` to a server's stdin at `fps`, until stopped or the pipe breaks."""

    def __init__(self, server: subprocess.Popen, picture: np.ndarray, fps: float = 30.0):
        self.server, self.picture, self.period = server, picture, 1.0 / fps
        self.stopped = False
        self.task = asyncio.create_task(asyncio.to_thread(self._write))

    def _write(self):
        while not self.stopped and self.server.poll() is None:
            try:
                self.server.stdin.write(self.picture.tobytes())
                self.server.stdin.flush()
            except (BrokenPipeError, ValueError):
                return
            time.sleep(self.period)

    async def stop(self):
        self.stopped = True
        await asyncio.wait_for(self.task, 5)


# --- against the RTSP server -------------------------------------------------------------------------


@needs_gstreamer
@pytest.mark.parametrize("decoder", ["gstreamer", "ffmpeg"])
def test_frames_arrive_preprocessed_in_order_with_capture_times(processes, decoder):
    _, url = processes.rtsp_server("--size", "320x240")
    rings = []

    async def scenario():
        async with streaming("rtsp", url, decoder=decoder) as source:
            assert isinstance(source, FrameSource)
            loop = asyncio.get_running_loop()
            source.subscribe(lambda: rings.append(threading.current_thread() is threading.main_thread()))
            await until(source, connected, 10, "connection")
            frames = await distinct_frames(source, 0.7)
            health = source.health(time.monotonic())
            assert loop.is_running()
        # Each new frame told the subscriber, in the loop's thread (the daemon ticks on it).
        assert len(rings) >= len(frames) and all(rings)
        # GStreamer says when each picture's last packet was in: before its decoding ended.
        if decoder == "gstreamer":
            assert all(f.arrived is not None and 0.0 <= f.received - f.arrived < 0.1 for f in frames)
        else:
            assert all(f.arrived is None for f in frames)
        assert len(frames) >= 10, f"only {len(frames)} frames in 0.7 s of a 30 fps stream"
        assert all(f.image.shape == IMAGE_SHAPE and f.image.dtype == np.uint8 for f in frames)
        assert all(b.seq > a.seq and b.received > a.received for a, b in zip(frames, frames[1:]))
        # Capture = receive - latency, less the frame's delay beyond the fastest one's (stream time).
        assert all(LATENCY - 1e-6 <= f.received - f.time < LATENCY + 0.25 for f in frames)
        assert health.frames >= frames[-1].seq + 1 and health.dropped == 0 and health.reconnects == 0
        assert 20 <= health.detail["fps"] <= 40 and health.detail["source_size"] == "320x240"
        assert health.detail["probe"] == "quick"  # RTSP's SDP carries the H.264 parameters

    asyncio.run(scenario())


@needs_gstreamer
def test_a_stream_of_pictures_below_the_minimum_size_is_a_frame_fault(processes):
    _, url = processes.rtsp_server("--size", "2048x16")

    async def scenario():
        async with streaming("rtsp", url) as source:
            await until(source, lambda h: h.wrong_size >= 10, 10, "ten wrong-size frames")
            health = source.health(time.monotonic())
            frame = source.latest()
        assert frame.fault == "picture 2048x16 is below the minimum 108x60 (video.min_width, video.min_height)"
        assert health.wrong_size >= 10 and health.as_dict()["wrong_size"] == health.wrong_size
        assert health.detail["frame_fault"] == frame.fault and health.detail["source_size"] == "2048x16"

    asyncio.run(scenario())


def test_a_picture_unlike_the_announced_size_or_too_small_is_marked_and_counted():
    config = StreamVideo(kind="rtsp", url="rtsp://127.0.0.1:1/x", min_width=160, min_height=90)
    source = StreamSource(config, MonotonicClock())
    source._announced_size = (320, 240)  # as _open reads it from the capture
    picture = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    assert source._accept(picture, 1.0, 0.0) and source.latest().fault is None
    for shape, words in (((2, 2, 3), "picture 2x2, the stream announced 320x240"),
                         ((16, 2048, 3), "picture 2048x16, the stream announced 320x240")):
        assert source._accept(np.zeros(shape, np.uint8), 2.0, 0.1)
        assert source.latest().fault == words and source.latest().image.shape == IMAGE_SHAPE
    source._announced_size = (150, 240)
    assert source._accept(np.zeros((240, 150, 3), np.uint8), 3.0, 0.2)
    assert source.latest().fault == "picture 150x240 is below the minimum 160x90 (video.min_width, video.min_height)"
    health = source.health(3.0)
    assert health.wrong_size == 3 and health.frames == 4 and health.dropped == 0
    with pytest.raises(ConfigError, match="video.min_width"):
        parse_config({"video": {"kind": "rtsp", "url": "rtsp://h/p", "min_width": 0}})


def quadrants(width: int, height: int, colours_bgr) -> np.ndarray:
    """A BGR picture of four solid quadrants: top left, top right, bottom left, bottom right."""
    picture = np.zeros((height, width, 3), np.uint8)
    for k, colour in enumerate(colours_bgr):
        row, column = divmod(k, 2)
        picture[row * height // 2 : (row + 1) * height // 2, column * width // 2 : (column + 1) * width // 2] = colour
    return picture


def quadrant_means_rgb(image: np.ndarray) -> np.ndarray:
    """Mean RGB of the middle of each quadrant of a (60, 108, 3) image, in quadrants() order."""
    rows, cols = image.shape[0] // 2, image.shape[1] // 2
    middles = [image[r * rows + 8 : (r + 1) * rows - 8, c * cols + 12 : (c + 1) * cols - 12]
               for r in (0, 1) for c in (0, 1)]  # fmt: skip
    return np.array([middle.reshape(-1, 3).mean(axis=0) for middle in middles])


@needs_gstreamer
def test_fed_colours_arrive_whole_and_the_newest_frame_wins(processes):
    width, height = 320, 240
    server, url = processes.rtsp_server("--size", f"{width}x{height}", feed=True)
    red, green, blue, white = (0, 0, 255), (0, 255, 0), (255, 0, 0), (255, 255, 255)  # BGR
    arrangements = [(red, green, blue, white), (white, red, green, blue), (blue, white, red, green)]

    async def scenario():
        feeder = Feeder(server, quadrants(width, height, arrangements[0]))
        try:
            async with streaming("rtsp", url) as source:
                await until(source, connected, 10, "connection")
                for colours in arrangements:  # every quadrant changes each time: no stale part of a picture
                    feeder.picture = quadrants(width, height, colours)
                    expected = np.array(colours, float)[:, ::-1]  # RGB after preprocess
                    seq = source.latest().seq

                    def shows_it(_health):
                        frame = source.latest()
                        return frame.seq > seq and np.abs(quadrant_means_rgb(frame.image) - expected).max() < 40

                    await until(source, shows_it, 3, f"picture {colours}")
        finally:
            await feeder.stop()

    asyncio.run(scenario())


@needs_gstreamer
def test_frozen_server_never_blocks_latest_and_recovers(processes):
    server, url = processes.rtsp_server("--size", "320x240")

    async def scenario():
        async with streaming("rtsp", url) as source:
            await until(source, connected, 10, "connection")
            server.send_signal(signal.SIGSTOP)
            frozen, slowest = time.monotonic(), 0.0
            while not lost(health := source.health(time.monotonic())):
                assert time.monotonic() - frozen < FAST["lost_after_ms"] / 1000 + MARGIN, health.as_dict()
                start = time.perf_counter()
                frame = source.latest()
                source.health(time.monotonic())
                slowest = max(slowest, time.perf_counter() - start)
                await asyncio.sleep(0.005)
            # A blocking accessor would wait out a read timeout (300 ms); these take microseconds.
            assert slowest < 0.15, f"latest() + health() took {slowest * 1000:.1f} ms on a frozen server"
            assert frame is not None and source.latest().seq == frame.seq
            assert "no frame for" in health.reason
            last_seq = frame.seq

            server.send_signal(signal.SIGCONT)
            await until(source, lambda h: connected(h) and source.latest().seq > last_seq, 8, "recovery")

            server.send_signal(signal.SIGSTOP)  # close() while the decoder waits on a frozen server
            await asyncio.sleep(0.2)
        server.send_signal(signal.SIGCONT)

    asyncio.run(scenario())


@needs_gstreamer
@pytest.mark.parametrize("new_size", ["320x240", "480x270"], ids=["same-size", "resolution-change"])
def test_server_killed_and_restarted_reconnects(processes, new_size):
    server, url = processes.rtsp_server("--size", "320x240")
    port = url.split(":")[2].split("/")[0]

    async def scenario():
        async with streaming("rtsp", url) as source:
            await until(source, connected, 10, "connection")
            server.kill()
            server.wait(timeout=10)
            await until(source, lost, FAST["lost_after_ms"] / 1000 + MARGIN, "loss")
            last_seq = source.latest().seq
            processes.rtsp_server("--size", new_size, port=int(port))
            await until(source, lambda h: connected(h) and source.latest().seq > last_seq, 10, "reconnection")
            health = source.health(time.monotonic())
            assert health.reconnects >= 1 and health.detail["source_size"] == new_size
            assert source.latest().image.shape == IMAGE_SHAPE

    asyncio.run(scenario())


# --- RTP described by an SDP file (how the Bebop 2 sends) ---------------------------------------------


def rtp_sender(processes: Processes, port: int, size: str) -> subprocess.Popen:
    width, height = size.split("x")
    pipeline = (
        f"videotestsrc is-live=true pattern=ball ! video/x-raw,width={width},height={height},framerate=30/1 "
        "! x264enc tune=zerolatency speed-preset=ultrafast threads=1 key-int-max=30 "
        f"! rtph264pay config-interval=-1 pt=96 ! udpsink host=127.0.0.1 port={port}"
    )
    return processes.start(["gst-launch-1.0", "-q", *pipeline.split()])


@needs_gstreamer
def test_sdp_rtp_stream_survives_garbage_size_changes_and_sender_restarts(processes, tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    sdp = tmp_path / "camera.sdp"  # as the Bebop's: no sprop-parameter-sets, SPS/PPS come in-band
    sdp.write_text(
        f"v=0\no=- 0 0 IN IP4 127.0.0.1\ns=test camera\nc=IN IP4 127.0.0.1\nt=0 0\n"
        f"m=video {port} RTP/AVP 96\na=rtpmap:96 H264/90000\n"
    )
    sender = rtp_sender(processes, port, "320x240")

    def frames_after(source):
        seq = source.latest().seq
        return lambda health: connected(health) and source.latest().seq > seq + 5

    async def scenario():
        async with streaming("sdp", str(sdp)) as source:
            await until(source, connected, 10, "connection")
            assert source.health(time.monotonic()).detail["probe"] == "full"  # waits for SPS in band
            rng = np.random.default_rng(0)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as noise:
                for _ in range(200):
                    garbage = rng.integers(0, 256, int(rng.integers(1, 1400)), dtype=np.uint8).tobytes()
                    noise.sendto(garbage, ("127.0.0.1", port))
            await until(source, frames_after(source), 5, "frames after garbage")
            assert source.health(time.monotonic()).detail["source_size"] == "320x240"

            # Another size at once, on the same open capture: OpenCV scales it to the size it opened with.
            sender.kill()
            sender.wait(timeout=10)
            following = rtp_sender(processes, port, "256x144")
            await until(source, frames_after(source), 10, "frames of the new size")
            assert source.latest().image.shape == IMAGE_SHAPE

            following.kill()
            following.wait(timeout=10)
            await until(source, lambda h: lost(h) and "timed out" in h.reason, 3 * 0.3 + MARGIN, "read timeout")
            rtp_sender(processes, port, "192x108")
            await until(source, frames_after(source), 10, "frames after reopening")
            health = source.health(time.monotonic())
            assert health.detail["source_size"] == "192x108" and health.reconnects >= 1
            assert source.latest().image.shape == IMAGE_SHAPE

    asyncio.run(scenario())


# --- no server, or one that never answers: no gstreamer needed ----------------------------------------


def test_no_server_reports_connecting_with_a_reason_and_closes_fast():
    url = f"rtsp://127.0.0.1:{free_port()}/front"

    async def scenario():
        async with streaming("rtsp", url, close_within=0.5) as source:  # a refusal holds nothing up
            await until(source, lambda h: "cannot open" in h.reason, 3, "reason")
            await asyncio.sleep(0.3)
            health = source.health(time.monotonic())
            assert health.connection is Connection.CONNECTING and health.frames == 0
            assert url in health.reason and source.latest() is None

    asyncio.run(scenario())


def test_server_that_accepts_and_never_answers_times_out_the_open():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)  # the kernel completes the handshakes; nobody ever reads or answers
        url = f"rtsp://127.0.0.1:{silent.getsockname()[1]}/front"

        async def scenario():
            async with streaming("rtsp", url, open_timeout_ms=300) as source:
                took = await until(source, lambda h: "no answer within 300 ms" in h.reason, 0.3 + MARGIN, "timeout")
                assert took >= 0.25 and source.health(time.monotonic()).connection is Connection.CONNECTING

        asyncio.run(scenario())


def test_missing_sdp_file_is_named(tmp_path):
    path = tmp_path / "nowhere.sdp"

    async def scenario():
        async with streaming("sdp", str(path)) as source:
            await until(source, lambda h: f"no SDP file at {path}" in h.reason, 2, "reason")
            assert source.health(time.monotonic()).connection is Connection.CONNECTING

    asyncio.run(scenario())


@needs_gstreamer
def test_what_the_gstreamer_decoder_says_when_it_fails_is_the_reason(tmp_path, caplog):
    path = tmp_path / "garbage.sdp"
    path.write_text("not a session description\n")

    async def scenario():
        async with streaming("sdp", str(path)) as source:
            await until(source, lambda h: f"cannot open {path}: gstreamer: " in h.reason, 5, "reason")
            assert source.health(time.monotonic()).connection is Connection.CONNECTING

    with caplog.at_level("INFO", logger="follower.video.native"):
        asyncio.run(scenario())
    assert any(r.getMessage().startswith("gstreamer: ") for r in caplog.records)  # in the journal too


def test_run_after_close_returns_at_once():
    source = StreamSource(StreamVideo(kind="rtsp", url="rtsp://127.0.0.1:9/front", **FAST), MonotonicClock())
    source.close()
    asyncio.run(asyncio.wait_for(source.run(), 1.0))
    with pytest.raises(RuntimeError, match="twice"):
        asyncio.run(source.run())


# --- pieces ---------------------------------------------------------------------------------------------


def test_unusable_pictures_are_dropped_and_counted():
    source = StreamSource(StreamVideo(kind="rtsp", url="rtsp://127.0.0.1:9/front", **FAST), MonotonicClock())
    unusable = [None, np.zeros((0, 0, 3), np.uint8), np.zeros((48, 64), np.uint8),
                np.zeros((48, 64, 4), np.uint8), np.zeros((48, 64, 3), np.float32), "not a picture"]  # fmt: skip
    for picture in unusable:
        assert not source._accept(picture, received=1.0, pts=0.0)
    assert source.latest() is None and source.health(1.0).dropped == len(unusable)

    assert source._accept(np.full((480, 640, 3), (255, 0, 0), np.uint8), received=2.0, pts=0.0)  # BGR blue
    frame, health = source.latest(), source.health(2.0)
    assert frame.seq == 0 and frame.image.shape == IMAGE_SHAPE and tuple(frame.image[0, 0]) == (0, 0, 255)
    assert health.connection is Connection.CONNECTED and health.frames == 1 and health.dropped == len(unusable)
    assert health.detail["source_size"] == "640x480"


def test_stream_time_removes_transport_jitter_and_resets_on_a_new_timeline():
    latency = 0.04
    timing = _StreamTime(latency)
    rng = np.random.default_rng(1)
    offset = 100.0  # the camera's clock reads 100 s behind ours
    pts = np.arange(60) / 30.0
    delays = latency + rng.uniform(0.0, 0.03, pts.size)
    delays[5] = latency  # one frame came the fastest way
    captures = np.array([timing.capture_time(p, p + offset + d) for p, d in zip(pts, delays)])
    np.testing.assert_allclose(captures[5:], pts[5:] + offset, atol=1e-9)  # exact once the fastest was seen
    assert np.all(captures <= pts + offset + delays - latency + 1e-12)  # never later than receive - latency

    assert timing.capture_time(0.0, 200.0) == pytest.approx(200.0 - latency)  # timestamps restarted
    assert timing.capture_time(0.0, 200.5) == pytest.approx(200.5 - latency)  # or none at all

    # A camera clock slower than ours by 1 %: the window follows it, so the error stays within 2 s of drift.
    timing.reset()
    received = np.arange(0, 10, 1 / 30)
    errors = [timing.capture_time(t * 0.99, t + latency) - t for t in received]
    assert max(abs(e) for e in errors) < 0.021


@pytest.mark.parametrize(
    "video, message",
    [
        ({"kind": "rtsp", "url": "configs/bebop.sdp"}, "kind 'rtsp' needs an rtsp:// URL"),
        ({"kind": "sdp", "url": "rtsp://127.0.0.1/front"}, "kind 'sdp' needs the path of an SDP file"),
        ({"kind": "rtsp", "url": "rtsp://h/p", "latency_ms": -1}, "video.latency_ms = -1"),
        ({"kind": "rtsp", "url": "rtsp://h/p", "lost_after_ms": 0}, "video.lost_after_ms = 0"),
        ({"kind": "rtsp", "url": "rtsp://h/p", "reconnect_max_ms": 1e6}, "video.reconnect_max_ms = 1000000"),
        ({"kind": "rtsp", "url": "rtsp://h/p", "reconnect_min_ms": 900, "reconnect_max_ms": 800}, "exceeds"),
    ],
)
def test_stream_config_refuses_bad_values(video, message):
    with pytest.raises(ConfigError) as info:
        parse_config({"video": video}, "x.toml")
    assert message in str(info.value)


def test_stream_config_defaults():
    video = parse_config({"video": {"kind": "sdp", "url": "configs/bebop.sdp"}}).video
    assert (video.open_timeout_ms, video.read_timeout_ms, video.lost_after_ms) == (3000, 500, 500.0)
    assert video.reconnect_min_ms <= video.reconnect_max_ms and video.latency_ms > 0


def test_the_auto_decoder_is_gstreamer_where_installed_and_ffmpeg_elsewhere(monkeypatch):
    from follower.video import stream

    stream.gstreamer_missing.cache_clear()
    try:
        assert stream.resolve_decoder("auto") == "gstreamer"  # make system-deps installs it here
        assert stream.resolve_decoder("ffmpeg") == "ffmpeg"
        stream.gstreamer_missing.cache_clear()
        monkeypatch.setattr(stream, "SYSTEM_PYTHON", "/nonexistent/python3")  # a station without Debian's python
        assert "cannot run it" in stream.gstreamer_missing()
        assert stream.resolve_decoder("auto") == "ffmpeg" and stream.resolve_decoder("gstreamer") == "gstreamer"
    finally:
        stream.gstreamer_missing.cache_clear()
