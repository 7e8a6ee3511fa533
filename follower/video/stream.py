"""The camera over the network: RTSP (a URL) or RTP described by an SDP file (the Bebop 2), decoded in a
thread of its own that keeps only the newest frame, and tells subscribers (the tick) of each one.

Two decoders (video.decoder; "auto", the default, is GStreamer where it is installed, else FFmpeg);
bench/video_latency.py --decoder measures both on loopback (BENCHMARKS.md has the figures):
- "gstreamer": gst_decoder.py in a process of its own (Debian's python3-gi), rtspsrc or
  sdpdemux with no jitter buffer, rtph264depay, avdec_h264 on one thread, raw pictures over a pipe.
  The depayloader closes a picture at its last packet (the RTP marker): glass to latest() takes a few
  milliseconds. It also says when that last packet was in (Frame.arrived). Each picture
  comes with its negotiated size, so a size change mid-stream is announced (no frame fault), and
  the open and read timeouts below are its own: no picture within them ends the process.
- "ffmpeg": OpenCV's FFmpeg backend, one decoder thread (no frame-threading delay). Its H.264 parser
  closes a picture only when the next one starts: glass to latest() is a frame period more, at any
  frame rate; FFmpeg's low-delay flags (flags low_delay, max_delay 0, reorder_queue_size 0) change
  nothing, fflags nobuffer loses the first key frame (below).
With FFmpeg:
- RTSP opens with a probe of the first packet only, which it keeps: the server's session description
  carries the H.264 parameters (sprop-parameter-sets), so the first frame comes 0.08 s after the open
  starts, which is what a reconnect costs. FFmpeg's default probe takes about 1 s; `fflags nobuffer`
  would throw the probed packet (the start of the key frame) away, so that the first picture waited a
  whole key-frame interval.
- Without those parameters (an SDP file such as the Bebop's, or an RTSP server that leaves them out)
  a quick probe leaves a capture with no picture size, which never decodes. SDP files, and RTSP
  after such a capture, get a full probe: it waits for the next key frame and keeps it (fpsprobesize
  0: FFmpeg's default also estimates the frame rate, over a second more).
- `flags low_delay` is a decoder flag, and OpenCV hands these options to the demuxer only; it made no
  difference, so it is not set.
- Timeouts on open and read stop a frozen server from hanging the decoder: read() then returns False
  after two or three read timeouts, and close() waits for that at most.
- OpenCV scales a picture whose size changes mid-stream to the size the capture opened with; the
  stretch to the policy's 108x60 is the same either way, and the new size shows after a reconnect.
With either:
- A picture whose size is not the one the capture announced, or below video.min_width x
  video.min_height (2x2, 2048x16: nothing to fly on once stretched to 108x60), is a frame fault: the
  frame is marked (Frame.fault) and counted (VideoHealth.wrong_size), and the supervisor holds on it.
- Pictures sent as several slices each (x264's sliced threads) arrive with parts of every picture
  stale, silently (no decoder error). The senders here use one slice per picture; a camera that slices
  its pictures must be checked (as tests/test_video.py's quadrant test does) before it flies.
- With `timecode = true` (the simulated vehicles' cameras), each frame's render time is read from the
  strip below its picture (follower/video/timecode.py), which is cropped before preprocessing, and is
  the frame's capture time: frame ages are then measured from the glass. A frame whose strip does not
  read (or reads a time after its arrival: not this host's clock) keeps the estimate and is counted.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import math
import os
import select
import struct
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from follower.core.io import Connection, Frame, VideoHealth
from follower.video.native_log import level_of
from follower.video.native_log import log as native_log
from follower.video import timecode
from follower.video.preprocess import preprocess

# The FFmpeg backend reads this variable when a capture opens: one open at a time sets it.
_OPTIONS_VARIABLE = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
_OPEN_LOCK = threading.Lock()
_PROTOCOL = {"rtsp": "rtsp_transport;tcp", "sdp": "protocol_whitelist;file,udp,rtp"}
_QUICK_PROBE = "probesize;32|analyzeduration;0"
_FULL_PROBE = "fpsprobesize;0"

_FPS_WINDOW = 30  # frames over which the reported rate is measured
_TIMING_WINDOW_S = 2.0  # the fastest frame of this span anchors stream time to ours
# A coded render time after the receive time (beyond rounding) is another clock's: not believed. An
# old one is: the frame is then judged stale, the safe side.
_TIMECODE_AHEAD_S = 0.005


class _StreamTime:
    """Maps a stream's presentation times (the camera's own clock) onto the daemon's clock.

    A frame delayed on the way has a larger (receive - pts) than one that was not; the smallest offset
    seen over a short window is the undelayed path, whose latency the configuration estimates. The
    window keeps camera clock drift out; a stream without timestamps, or one that restarts them, resets
    it, which gives exactly receive time - latency.
    """

    def __init__(self, latency: float):
        self.latency = latency
        # (received, receive - pts), offsets increasing: its head is the window's smallest offset.
        self._offsets: collections.deque[tuple[float, float]] = collections.deque()
        self._last_pts: float | None = None

    def reset(self) -> None:
        self._offsets.clear()
        self._last_pts = None

    def capture_time(self, pts: float, received: float) -> float:
        if self._last_pts is not None and pts <= self._last_pts:
            self._offsets.clear()
        self._last_pts = pts
        offset = received - pts
        while self._offsets and self._offsets[-1][1] >= offset:
            self._offsets.pop()
        self._offsets.append((received, offset))
        while self._offsets[0][0] < received - _TIMING_WINDOW_S:
            self._offsets.popleft()
        return pts + self._offsets[0][1] - self.latency


_GST_DECODER = Path(__file__).with_name("gst_decoder.py")
_GST_HEADER = struct.Struct("<4sIIqd")  # gst_decoder.HEADER: magic, width, height, pts ns (-1: none), depayloaded
_GST_MAGIC = b"FRM1"
SYSTEM_PYTHON = "/usr/bin/python3"  # python3-gi is visible from Debian's python only


@functools.cache
def gstreamer_missing() -> str | None:
    """Why the GStreamer decoder cannot run here (its elements asked once, by gst_decoder.py --check), or None."""
    try:
        check = subprocess.run([SYSTEM_PYTHON, str(_GST_DECODER), "--check"], capture_output=True, text=True,
                               timeout=20)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"{SYSTEM_PYTHON} cannot run it: {exc}"
    return None if check.returncode == 0 else (check.stderr.strip().splitlines() or ["its check failed"])[-1]


def resolve_decoder(decoder: str) -> str:
    """video.decoder as it will decode: "auto" is GStreamer where it is installed, else FFmpeg (said once)."""
    if decoder != "auto":
        return decoder
    missing = gstreamer_missing()
    if missing is not None:
        native_log.info("video: decoding with FFmpeg (a frame period more latency than GStreamer): %s", missing)
        return "ffmpeg"
    return "gstreamer"


class GstCapture:
    """The GStreamer decoder (gst_decoder.py, its own process) behind the part of cv2.VideoCapture's
    interface StreamSource uses. Open = the first picture decoded within the open timeout (kept for
    the first read()); a read with no picture within the read timeout fails, as FFmpeg's does."""

    def __init__(self, kind: str, url: str, open_timeout_ms: int, read_timeout_ms: int):
        self.read_timeout = read_timeout_ms / 1000.0
        self.size = (0, 0)
        self.pts_ms = 0.0  # none: StreamSource's timing then falls back to receive - latency
        self.depayloaded: float | None = None  # CLOCK_MONOTONIC time of the last picture's last packet
        self.error = ""
        self.timed_out = False
        self._first = None
        self._said: collections.deque[str] = collections.deque(maxlen=5)  # its last lines on stderr
        try:
            self._process = subprocess.Popen([SYSTEM_PYTHON, str(_GST_DECODER), "--kind", kind, "--url", url],
                                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as exc:
            self._process, self.error = None, f"cannot start the GStreamer decoder: {exc}"
            return
        # Drained as it comes (a full pipe would stop the decoder), into the journal as FFmpeg's are.
        threading.Thread(target=self._drain_stderr, name="gstreamer stderr", daemon=True).start()
        self._first = self._read_picture(open_timeout_ms / 1000.0)

    def isOpened(self) -> bool:  # noqa: N802 - cv2.VideoCapture's name
        return self._first is not None

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.size[0])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.size[1])
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.pts_ms
        return 0.0

    def read(self):
        if self._first is not None:
            image, self._first = self._first, None
            return True, image
        image = self._read_picture(self.read_timeout)
        return image is not None, image

    def _read_exactly(self, n: int, deadline: float) -> bytes | None:
        fd, chunks, left = self._process.stdout.fileno(), [], n
        while left:
            wait = deadline - time.monotonic()
            if wait <= 0 or not select.select([fd], [], [], wait)[0]:
                self.timed_out, self.error = True, "timed out: no picture"
                return None
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                self.error = self._exit_reason()
                return None
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)

    def _read_picture(self, timeout: float):
        if self._process is None:
            return None
        deadline = time.monotonic() + timeout
        header = self._read_exactly(_GST_HEADER.size, deadline)
        if header is None:
            return None
        magic, width, height, pts, depayloaded = _GST_HEADER.unpack(header)
        if magic != _GST_MAGIC or not (0 < width <= 8192 and 0 < height <= 8192):
            self.error = "the GStreamer decoder wrote something other than a picture"
            return None
        # A picture already in flight gets the rest of a read timeout from its header on.
        data = self._read_exactly(width * height * 3, max(deadline, time.monotonic() + self.read_timeout))
        if data is None:
            return None
        self.pts_ms = pts / 1e6 if pts >= 0 else 0.0
        self.size = (width, height)
        self.depayloaded = depayloaded if math.isfinite(depayloaded) else None
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)

    def _drain_stderr(self) -> None:
        for raw in self._process.stderr:
            line = raw.decode(errors="replace").strip()
            if line:
                self._said.append(line)
                native_log.log(level_of(line), "gstreamer: %s", line)

    def _exit_reason(self) -> str:
        try:
            self._process.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            return "the GStreamer decoder closed its output"
        time.sleep(0.05)  # its last words, through the drain
        return self._said[-1] if self._said else f"the GStreamer decoder exited with status {self._process.returncode}"

    def release(self) -> None:
        if self._process is None or self._process.poll() is not None:
            return
        self._process.terminate()
        try:
            self._process.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()


class StreamSource:
    """follower.core.io.FrameSource for config kinds "rtsp" (url = rtsp://...) and "sdp" (url = SDP file)."""

    def __init__(self, config, clock):
        if config.kind not in _PROTOCOL:
            raise ValueError(f"video kind must be one of {sorted(_PROTOCOL)}, got {config.kind!r}")
        self.kind = config.kind
        self.url = config.url
        self.decoder = resolve_decoder(config.decoder)
        self.clock = clock
        self.open_timeout_ms = int(config.open_timeout_ms)
        self.read_timeout_ms = int(config.read_timeout_ms)
        self.lost_after = config.lost_after_ms / 1000.0
        self.reconnect_min = config.reconnect_min_ms / 1000.0
        self.reconnect_max = config.reconnect_max_ms / 1000.0
        self._timing = _StreamTime(config.latency_ms / 1000.0)
        self.timecode = config.timecode
        self._timecode_misses = 0  # time-coded frames whose code did not read (or was not believable)
        self._probe_fully = config.kind == "sdp"  # or, for RTSP, once a quick probe found no picture size
        self.min_size = (config.min_width, config.min_height)
        self._announced_size: tuple[int, int] | None = None  # the open capture's picture size

        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # guards the fields below; held only to copy or swap them
        self._frame: Frame | None = None
        self._seq = 0
        self._dropped = 0
        self._wrong_size = 0
        self._frame_fault = ""  # why the last wrong-size frame was one
        self._reconnects = 0
        self._reason = f"opening {self.url}"
        self._source_size: tuple[int, int] | None = None
        self._receive_times: collections.deque[float] = collections.deque(maxlen=_FPS_WINDOW)
        self._subscribers: list = []
        self._loop: asyncio.AbstractEventLoop | None = None  # run()'s, where subscribers are called

    # --- the FrameSource contract -----------------------------------------------------------------

    async def run(self) -> None:
        if self._thread is not None:
            raise RuntimeError("StreamSource.run() called twice")
        loop = self._loop = asyncio.get_running_loop()
        ended = loop.create_future()

        def decode_then_wake():
            try:
                self._decode_until_closed()
            finally:
                try:
                    loop.call_soon_threadsafe(lambda: ended.done() or ended.set_result(None))
                except RuntimeError:  # the loop has already closed: nobody waits for us
                    pass

        self._thread = threading.Thread(target=decode_then_wake, name=f"video {self.url}", daemon=True)
        self._thread.start()
        try:
            await ended
        finally:
            self.close()

    def latest(self) -> Frame | None:
        return self._frame  # swapped whole under the lock by the decoder; reading a reference never waits

    def subscribe(self, callback) -> None:
        """callback() in run()'s loop after each new frame (handed over from the decoder thread)."""
        self._subscribers.append(callback)

    def health(self, now: float) -> VideoHealth:
        with self._lock:
            frame, reason = self._frame, self._reason
            frames, dropped, reconnects = self._seq, self._dropped, self._reconnects
            timecode_misses, wrong_size, frame_fault = self._timecode_misses, self._wrong_size, self._frame_fault
            times, size = tuple(self._receive_times), self._source_size
        last = frame.received if frame is not None else None
        if last is None:
            connection = Connection.CONNECTING
        elif now - last <= self.lost_after:
            connection, reason = Connection.CONNECTED, ""
        else:
            connection = Connection.LOST
            reason = f"no frame for {now - last:.1f} s" + (f"; {reason}" if reason else "")
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
        detail = {
            "fps": round(fps, 1) if connection is Connection.CONNECTED else 0.0,
            "url": self.url,
            "probe": "full" if self._probe_fully else "quick",
        }
        if size is not None:
            detail["source_size"] = f"{size[0]}x{size[1]}"
        if self.timecode:
            detail["timecode_misses"] = timecode_misses
        if frame_fault:
            detail["frame_fault"] = frame_fault
        return VideoHealth(connection, last, frames, dropped, reconnects, reason, detail, wrong_size)

    def close(self) -> None:
        """Ask the decoder to stop; it ends within open_timeout or about 3 read timeouts, and run() returns."""
        self._stop.set()

    # --- the decoder thread -----------------------------------------------------------------------

    def _decode_until_closed(self) -> None:
        delay = self.reconnect_min
        opened_before = False
        while not self._stop.is_set():
            capture, outcome = self._open()
            if capture is not None:
                if opened_before:
                    with self._lock:
                        self._reconnects += 1
                opened_before = True
                self._set_reason(f"opened {self.url}, waiting for a frame")
                try:
                    decoded, outcome = self._read_until_failure(capture)
                finally:
                    capture.release()
                if decoded:
                    delay = self.reconnect_min
            if self._stop.is_set():
                break
            self._set_reason(f"{outcome}; retrying in {delay:.1f} s")
            if self._stop.wait(delay):
                break
            self._set_reason(f"{outcome}; reopening")
            delay = min(2.0 * delay, self.reconnect_max)

    def _open(self) -> tuple[cv2.VideoCapture | GstCapture | None, str]:
        """An opened capture, or None and why not."""
        if self.kind == "sdp" and not Path(self.url).is_file():
            return None, f"no SDP file at {self.url}"
        if self.decoder == "gstreamer":
            capture = GstCapture(self.kind, self.url, self.open_timeout_ms, self.read_timeout_ms)
            if not capture.isOpened():
                capture.release()
                if capture.timed_out:
                    return None, f"cannot open {self.url} (refused, or no answer within {self.open_timeout_ms} ms)"
                return None, f"cannot open {self.url}: {capture.error}"
            self._timing.reset()
            self._announced_size = capture.size
            return capture, ""
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, self.open_timeout_ms,
            cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_ms,
            cv2.CAP_PROP_N_THREADS, 1,
        ]  # fmt: skip
        with _OPEN_LOCK:
            previous = os.environ.get(_OPTIONS_VARIABLE)
            probe = _FULL_PROBE if self._probe_fully else _QUICK_PROBE
            os.environ[_OPTIONS_VARIABLE] = f"{_PROTOCOL[self.kind]}|{probe}"
            try:
                capture = cv2.VideoCapture(self.url, cv2.CAP_FFMPEG, params)
            finally:
                if previous is None:
                    del os.environ[_OPTIONS_VARIABLE]
                else:
                    os.environ[_OPTIONS_VARIABLE] = previous
        if not capture.isOpened():
            capture.release()
            return None, f"cannot open {self.url} (refused, or no answer within {self.open_timeout_ms} ms)"
        if capture.get(cv2.CAP_PROP_FRAME_WIDTH) <= 0:  # no SPS seen: read() would fail forever
            capture.release()
            if not self._probe_fully:
                self._probe_fully = True
                return None, f"no picture size in the first packet of {self.url}; probing fully"
            return None, f"no picture parameters from {self.url} within {self.open_timeout_ms} ms"
        self._timing.reset()
        self._announced_size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        return capture, ""

    def _read_until_failure(self, capture: cv2.VideoCapture) -> tuple[bool, str]:
        """Decode until the stream stops or close(): whether any frame was decoded, and why it stopped."""
        decoded = False
        try:
            while not self._stop.is_set():
                ok, image = capture.read()
                if not ok:
                    return decoded, getattr(capture, "error", "") or "stream ended or timed out"
                received = self.clock.now()
                arrived = None  # when its last packet was in, where the decoder says (GStreamer)
                if isinstance(capture, GstCapture):
                    # Each picture's size is its negotiated caps: a new size mid-stream is announced.
                    self._announced_size = capture.size
                    if capture.depayloaded is not None:
                        arrived = received - max(0.0, time.monotonic() - capture.depayloaded)
                decoded |= self._accept(image, received, capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, arrived)
        except cv2.error as exc:  # a decoder failure is the stream's fault: reconnect rather than die
            return decoded, f"decoder error: {str(exc).strip().splitlines()[-1]}"
        return decoded, "closed"

    def _size_fault(self, carried: tuple[int, int], picture: tuple[int, int]) -> str | None:
        """Why a picture's size makes it a frame fault, or None: `carried` (what the stream sends, strip
        included) differs from the size the capture announced, or `picture` (what the policy would
        see) is below the configured minimum."""
        if self._announced_size is not None and carried != self._announced_size:
            return (f"picture {carried[0]}x{carried[1]}, the stream announced "
                    f"{self._announced_size[0]}x{self._announced_size[1]}")
        if picture[0] < self.min_size[0] or picture[1] < self.min_size[1]:
            return (f"picture {picture[0]}x{picture[1]} is below the minimum {self.min_size[0]}x{self.min_size[1]} "
                    "(video.min_width, video.min_height)")
        return None

    def _accept(self, image, received: float, pts: float, arrived: float | None = None) -> bool:
        """Preprocess a decoded picture and make it the newest frame; drop and count one that is unusable.
        A picture of the wrong size (_size_fault) is made the newest frame marked with its fault, and
        counted: the supervisor then holds on it, as on a corrupt frame."""
        usable = isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3 and image.size > 0
        usable = usable and (not self.timecode or image.shape[0] > timecode.STRIP_ROWS)
        if not usable or image.dtype != np.uint8:
            with self._lock:
                self._dropped += 1
            return False
        capture_time = self._timing.capture_time(pts, received)
        size = (image.shape[1], image.shape[0])  # what the stream carries, strip included
        if self.timecode:
            image, ms = timecode.split(image)  # the policy never sees the strip
            rendered = timecode.unwrap(ms, received) if ms is not None else None
            if rendered is not None and rendered - received <= _TIMECODE_AHEAD_S:
                capture_time = rendered
            else:
                with self._lock:
                    self._timecode_misses += 1
        fault = self._size_fault(size, (image.shape[1], image.shape[0]))
        policy_image = preprocess(image, color="bgr")
        with self._lock:
            self._frame = Frame(image=policy_image, time=capture_time, seq=self._seq, received=received, fault=fault,
                                arrived=arrived)
            if fault is not None:
                self._wrong_size += 1
                self._frame_fault = fault
            self._seq += 1
            self._source_size = size
            self._receive_times.append(received)
        self._notify()
        return True

    def _notify(self) -> None:
        loop = self._loop
        for callback in self._subscribers if loop is not None else ():
            try:
                loop.call_soon_threadsafe(callback)
            except RuntimeError:  # the loop has closed: nobody ticks on frames any more
                return

    def _set_reason(self, reason: str) -> None:
        with self._lock:
            self._reason = reason
