"""The render-time strip (follower.video.timecode) through real H.264 (x264 via GStreamer, decoded by
OpenCV's FFmpeg, as in flight), and read by the network camera (follower.video.stream) off a real RTP
stream: the right time or none, never a wrong one, and the policy's picture untouched by it."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import time

import cv2
import numpy as np
import pytest

from follower.sim.vehicles.camera import SIZE, sdp_text
from follower.video import timecode
from follower.video.preprocess import preprocess
from tests.sockets import free_port
from tests.test_video import DEBIAN_PYTHON, SERVER, Processes, needs_gstreamer, read_line, streaming, until

WIDTH, HEIGHT = SIZE  # the simulated vehicles' camera


def pictures(count: int, rng) -> list[np.ndarray]:
    """BGR pictures that are hard on the strip's neighbourhood: smooth scenes, noise, black, white, flat."""
    out = []
    for i in range(count):
        kind = i % 5
        if kind == 0:  # a smooth scene with edges (what a render looks like)
            low = rng.integers(0, 256, (4, 6, 3), dtype=np.uint8)
            picture = cv2.resize(low, (WIDTH, HEIGHT), interpolation=cv2.INTER_CUBIC)
            cv2.rectangle(picture, tuple(int(v) for v in rng.integers(0, 100, 2)), (150, 110), (255, 255, 255), -1)
        elif kind == 1:
            picture = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)  # the "corrupt noise" fault
        elif kind == 2:
            picture = np.zeros((HEIGHT, WIDTH, 3), np.uint8)  # the "black" fault
        elif kind == 3:
            picture = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
        else:
            picture = np.full((HEIGHT, WIDTH, 3), (0, 160, 0), np.uint8)  # "corrupt green"
        out.append(picture)
    return out


def through_h264(frames: list[np.ndarray], tmp_path, fps: int = 30) -> list[np.ndarray]:
    """Encode with the senders' x264 settings (follower/sim/vehicles/camera_sender.py), decode with OpenCV's FFmpeg."""
    height, width = frames[0].shape[:2]
    path = tmp_path / "coded.mkv"
    pipeline = (
        f"fdsrc fd=0 blocksize={width * height * 3} ! rawvideoparse width={width} height={height} format=bgr "
        f"framerate={fps}/1 ! videoconvert ! x264enc tune=zerolatency speed-preset=ultrafast threads=1 "
        f"key-int-max={fps} ! video/x-h264,profile=constrained-baseline ! h264parse ! matroskamux "
        f"! filesink location={path}"
    )
    encoder = subprocess.run(["gst-launch-1.0", "-q", "-e", *pipeline.split()], input=b"".join(f.tobytes() for f in frames),
                             capture_output=True, timeout=120)
    assert encoder.returncode == 0, encoder.stderr.decode()[-2000:]
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    decoded = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        decoded.append(image)
    capture.release()
    return decoded


@needs_gstreamer
def test_render_times_read_back_exactly_through_h264_and_the_picture_is_the_one_sent(tmp_path):
    rng = np.random.default_rng(7)
    count = 300
    times = list(rng.uniform(0.0, 2.0**32 / 1000.0, count - 4)) + [0.0, 4294967.295, 1e6 + 0.0005, 12345.678]
    sent = pictures(count, rng)
    decoded = through_h264([timecode.stamp(p, t) for p, t in zip(sent, times)], tmp_path)
    assert len(decoded) == count
    for i, (frame, picture, t) in enumerate(zip(decoded, sent, times)):
        cropped, ms = timecode.split(frame)
        assert ms == round(t * 1000.0) % 2**32, f"frame {i}: read {ms}, sent {round(t * 1000.0) % 2**32}"
        assert cropped.shape == picture.shape
        # Compression noise only: the strip does not bleed into the picture (a shifted crop would).
        error = np.abs(preprocess(cropped).astype(int) - preprocess(picture).astype(int))
        assert (error.mean() < 3.0 if i % 5 != 1 else error.mean() < 40.0), (i, error.mean())


def test_the_crop_gives_the_policy_exactly_the_picture_without_a_time_code():
    rng = np.random.default_rng(1)
    picture = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    frame = timecode.stamp(picture, 1234.5)
    assert frame.shape == (HEIGHT + timecode.STRIP_ROWS, WIDTH, 3)
    cropped, ms = timecode.split(frame)
    assert ms == 1234500
    np.testing.assert_array_equal(preprocess(cropped), preprocess(picture))


def test_pixels_that_are_not_a_time_code_never_read_as_one():
    rng = np.random.default_rng(3)
    frame = timecode.stamp(np.zeros((HEIGHT, WIDTH, 3), np.uint8), 42.0)
    assert timecode.split(frame)[1] == 42000
    for row, column in timecode._cells(WIDTH):  # any one bit's cell flipped: the sync or the CRC catches it
        broken = frame.copy()
        broken[HEIGHT + row : HEIGHT + row + timecode.CELL, column : column + timecode.CELL] ^= 255
        assert timecode.split(broken)[1] is None, (row, column)
    grey = frame.copy()
    grey[HEIGHT + 2 : HEIGHT + 6, 2:6] = 128  # a cell that is neither black nor white
    assert timecode.split(grey)[1] is None
    cell_rows, cell_cols = timecode.STRIP_ROWS // timecode.CELL, WIDTH // timecode.CELL
    reads = 0
    for _ in range(2000):  # camera-like noise never reads; random black/white cells pass about 2**-16 of the time
        noise = rng.integers(0, 256, (HEIGHT + timecode.STRIP_ROWS, WIDTH, 3), dtype=np.uint8)
        assert timecode.split(noise)[1] is None
        cells = rng.integers(0, 2, (cell_rows, cell_cols), dtype=np.uint8) * 255
        binary = np.repeat(np.repeat(cells, timecode.CELL, 0), timecode.CELL, 1)[..., None].repeat(3, 2)
        reads += timecode.split(np.concatenate([noise[:HEIGHT], binary]))[1] is not None
    assert reads <= 1
    with pytest.raises(ValueError, match="uint8 picture"):
        timecode.stamp(np.zeros((HEIGHT, 100, 3), np.uint8), 1.0)  # too narrow for the code
    with pytest.raises(ValueError, match="more than 16 rows"):
        timecode.split(np.zeros((16, WIDTH, 3), np.uint8))


def test_unwrap_picks_the_time_nearest_the_readers_clock():
    assert timecode.unwrap(1000, 1.030) == 1.0
    now = 2.0**32 / 1000.0 + 5.0  # the reader's clock has wrapped the code's 32 bits once
    assert timecode.unwrap(round((now - 0.040) * 1000) % 2**32, now) == pytest.approx(now - 0.040, abs=1e-3)
    assert timecode.unwrap(2**32 - 10, 0.005) == pytest.approx(-0.010)  # coded 10 ms before the wrap


# --- read by the network camera off a real RTP stream ------------------------------------------------


@pytest.fixture
def processes():
    children = Processes()
    yield children
    children.end_all()


def rtp_sender(processes: Processes, port: int, *args: str):
    command = [DEBIAN_PYTHON, str(SERVER), "--udp", str(port), *args]
    sender = processes.start(command, stdin=subprocess.PIPE if "--stdin" in args else subprocess.DEVNULL,
                             stdout=subprocess.PIPE)
    line = read_line(sender.stdout, timeout=15)
    assert line == f"ready rtp://127.0.0.1:{port}\n".encode(), f"rtsp_server said {line!r} (exit {sender.poll()})"
    return sender


@needs_gstreamer
def test_the_stream_source_takes_the_render_time_from_the_strip_and_crops_it(processes, tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    sdp = tmp_path / "camera.sdp"
    sdp.write_text(sdp_text(port))
    size = f"{WIDTH}x{HEIGHT + timecode.STRIP_ROWS}"
    sender = rtp_sender(processes, port, "--stdin", "--size", size, "--fps", "30")
    rendered: dict[int, float] = {}  # ms code -> the time painted
    picture = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)

    async def feed():
        while True:
            t = time.monotonic()
            rendered[round(t * 1000.0)] = t
            sender.stdin.write(timecode.stamp(picture, t).tobytes())
            sender.stdin.flush()
            await asyncio.sleep(1 / 30)

    async def scenario():
        feeding = asyncio.create_task(feed())
        try:
            async with streaming("sdp", str(sdp), timecode=True) as source:
                await until(source, lambda h: h.frames > 40, 15, "frames")
                frame = source.latest()
                assert frame.image.shape == (60, 108, 3) and abs(int(frame.image.mean()) - 90) <= 2  # no strip
                assert round(frame.time * 1000.0) in rendered  # the painted time, to the millisecond
                assert 0 < frame.received - frame.time < 1.0
                health = source.health(time.monotonic())
                assert health.detail["timecode_misses"] == 0 and health.detail["source_size"] == size
        finally:
            feeding.cancel()

    asyncio.run(scenario())


@needs_gstreamer
def test_a_stream_without_a_time_code_falls_back_to_the_estimate_and_counts_the_misses(processes, tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    sdp = tmp_path / "camera.sdp"
    sdp.write_text(sdp_text(port))
    rtp_sender(processes, port, "--size", "320x240", "--fps", "30")  # a test pattern, no strip

    async def scenario():
        async with streaming("sdp", str(sdp), timecode=True) as source:
            await until(source, lambda h: h.frames > 10, 15, "frames")
            frame, health = source.latest(), source.health(time.monotonic())
            assert health.detail["timecode_misses"] >= health.frames - 1 > 0
            assert frame.image.shape == (60, 108, 3)
            assert 0 < frame.received - frame.time < 0.5  # the stream-time estimate, latency_ms back

    asyncio.run(scenario())


def test_a_coded_time_after_the_arrival_is_another_clocks_and_an_old_one_is_believed():
    from follower.config import StreamVideo
    from follower.video.stream import StreamSource

    source = StreamSource(StreamVideo(kind="sdp", url="unused.sdp", timecode=True, latency_ms=40.0), clock=None)
    picture = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    received = 5000.0
    assert source._accept(timecode.stamp(picture, received - 10.0), received, pts=1.0)
    assert source.latest().time == pytest.approx(received - 10.0)  # old, and said so: the stale check hovers
    assert source._accept(timecode.stamp(picture, received + 0.5), received + 0.033, pts=1.033)
    assert source.latest().time == pytest.approx(received + 0.033 - 0.040)  # the estimate, not the future
    assert source.health(received + 0.04).detail["timecode_misses"] == 1
    assert not source._accept(np.zeros((timecode.STRIP_ROWS, WIDTH, 3), np.uint8), received + 0.07, pts=1.066)
    assert source.health(received + 0.08).dropped == 1  # no picture above the strip: dropped, counted
