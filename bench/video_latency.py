"""Glass to latest(): the network camera's latency on loopback, through a real sender and decoder.

Frames carrying a time code go into a real sender and come out of follower.video.stream.StreamSource.latest().

    python -m bench video_latency [--kind rtsp|sdp] [--decoder gstreamer|ffmpeg] [--seconds 15]
        [--size 640x480] [--fps 30] [--json PATH]

rtsp: follower/sim/vehicles/camera_sender.py --stdin (GStreamer RTSP server, x264 zero-latency), read over TCP.
sdp:  gst-launch-1.0 fdsrc ! x264enc ! rtph264pay ! udpsink, read through an SDP file (the Bebop's way).
"Glass" is the moment a frame is written into the sender's stdin: the figure covers encoding,
packetising, the loopback hop, decoding and preprocessing to 108x60. The frame's index is painted as 16
black or white cells large enough to survive H.264 and the shrink, and read back from the 108x60 image.
Prints p50/p90/p99 of the latency and the error of the two capture-time estimates (receive - latency,
and the stream-timestamp mapping that Frame.time carries). No asserts.
"""

import argparse
import asyncio
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench import ROOT, frame_size, need_gstreamer, positive, standalone
from follower.config import StreamVideo
from follower.video.stream import StreamSource, resolve_decoder

BITS = 16
COLUMNS = 8  # cells per row; two rows across the top of the frame
WARM_UP_S = 1.0


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()


def paint(index: int, width: int, height: int, phase: float) -> np.ndarray:
    """A BGR frame: a moving bar on grey below, the index's bits as cells across the top quarter."""
    frame = np.full((height, width, 3), 96, np.uint8)
    bar = int(phase * width) % width
    frame[height // 3 :, bar : bar + width // 16] = (40, 160, 220)
    cell_w, cell_h = width // COLUMNS, height // 8
    for bit in range(BITS):
        row, column = divmod(bit, COLUMNS)
        value = 255 if index >> bit & 1 else 0
        frame[row * cell_h : (row + 1) * cell_h, column * cell_w : (column + 1) * cell_w] = value
    return frame


def read_index(image: np.ndarray) -> int:
    """The index painted by paint(), from the preprocessed (60, 108, 3) image."""
    rows, cols = image.shape[:2]
    cell_w, cell_h = cols / COLUMNS, rows / 8
    index = 0
    for bit in range(BITS):
        row, column = divmod(bit, COLUMNS)
        y, x = int((row + 0.5) * cell_h), int((column + 0.5) * cell_w)
        if image[y - 1 : y + 2, x - 2 : x + 3].mean() > 128:
            index |= 1 << bit
    return index


def start_sender(kind: str, width: int, height: int, fps: int, workdir: Path):
    """The sender process (frames go to its stdin) and the StreamSource url."""
    if kind == "rtsp":
        server = subprocess.Popen(
            ["/usr/bin/python3", str(ROOT / "follower" / "sim" / "vehicles" / "camera_sender.py"), "--port", "0", "--stdin",
             "--size", f"{width}x{height}", "--fps", str(fps)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        )  # fmt: skip
        line = server.stdout.readline().decode()
        if not line.startswith("ready "):
            sys.exit(f"rtsp_server did not start: {line!r}")
        return server, line.split()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sdp = workdir / "bench.sdp"
    sdp.write_text(
        f"v=0\no=- 0 0 IN IP4 127.0.0.1\ns=bench\nc=IN IP4 127.0.0.1\nt=0 0\n"
        f"m=video {port} RTP/AVP 96\na=rtpmap:96 H264/90000\n"
    )
    pipeline = (
        f"fdsrc fd=0 blocksize={width * height * 3} ! rawvideoparse width={width} height={height} format=bgr "
        f"framerate={fps}/1 ! videoconvert "
        f"! x264enc tune=zerolatency speed-preset=ultrafast threads=1 key-int-max={fps} "  # one slice per picture
        f"! rtph264pay config-interval=-1 pt=96 ! udpsink host=127.0.0.1 port={port} sync=false"
    )
    return subprocess.Popen(["gst-launch-1.0", "-q", *pipeline.split()], stdin=subprocess.PIPE), str(sdp)


def feed(sender, width, height, fps, sent: dict, stop: threading.Event):
    """Write frames at `fps` on absolute deadlines; `sent` maps index -> time written."""
    period, start, index = 1.0 / fps, time.monotonic(), 0
    while not stop.is_set():
        frame = paint(index, width, height, index / (3 * fps)).tobytes()
        sent[index % (1 << BITS)] = time.monotonic()
        try:
            sender.stdin.write(frame)
            sender.stdin.flush()
        except (BrokenPipeError, ValueError):
            return
        index += 1
        time.sleep(max(0.0, start + index * period - time.monotonic()))


async def measure(url, kind, seconds, latency_ms, sent, decoder):
    config = StreamVideo(kind=kind, url=url, latency_ms=latency_ms, decoder=decoder)
    source = StreamSource(config, MonotonicClock())
    task = asyncio.create_task(source.run())
    rows, last_seq, start, unreadable = [], None, time.monotonic(), 0
    while time.monotonic() - start < seconds:
        frame = source.latest()
        if frame is not None and frame.seq != last_seq:
            last_seq = frame.seq
            glass = sent.get(read_index(frame.image))
            if glass is None or not 0 <= frame.received - glass < 5:
                unreadable += 1
            elif frame.received - start > WARM_UP_S:
                rows.append((frame.received - glass, frame.received - latency_ms / 1000 - glass, frame.time - glass))
        await asyncio.sleep(0.001)
    health = source.health(time.monotonic())
    source.close()
    await asyncio.wait_for(task, 10)
    return np.array(rows) * 1000, unreadable, health


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=("rtsp", "sdp"), default="rtsp")
    parser.add_argument("--seconds", type=positive(float, high=3600.0), default=15.0)
    parser.add_argument("--size", type=frame_size, default=(640, 480))
    parser.add_argument("--fps", type=positive(int, high=240), default=30)
    parser.add_argument("--decoder", choices=("gstreamer", "ffmpeg", "auto"), default=StreamVideo.model_fields["decoder"].default)
    parser.add_argument("--latency-ms", type=float, default=StreamVideo.model_fields["latency_ms"].default)
    args = parser.parse_args(argv)
    width, height = args.size
    need_gstreamer()
    decoder = resolve_decoder(args.decoder)  # "auto": GStreamer where it is installed

    sent, stop = {}, threading.Event()
    with tempfile.TemporaryDirectory() as workdir:
        sender, url = start_sender(args.kind, width, height, args.fps, Path(workdir))
        feeder = threading.Thread(target=feed, args=(sender, width, height, args.fps, sent, stop), daemon=True)
        feeder.start()
        try:
            ms, unreadable, health = asyncio.run(measure(url, args.kind, args.seconds, args.latency_ms, sent, decoder))
        finally:
            stop.set()
            sender.stdin.close()
            sender.terminate()
            sender.wait(timeout=10)

    if len(ms) == 0:
        sys.exit(f"no frame measured: {health.as_dict()}")
    pct = lambda column, q: float(np.percentile(ms[:, column], q))  # noqa: E731
    print(f"{args.kind} {width}x{height} at {args.fps} fps, {decoder}, {len(ms)} frames measured after {WARM_UP_S:.0f} s, "
          f"{unreadable} time codes unreadable; decoder: {health.frames} frames, {health.dropped} dropped, "
          f"{health.reconnects} reconnects, {health.detail.get('fps')} fps")  # fmt: skip
    print(f"glass to latest(): min {ms[:, 0].min():5.1f}  p50 {pct(0, 50):5.1f}  p90 {pct(0, 90):5.1f}  "
          f"p99 {pct(0, 99):5.1f}  max {ms[:, 0].max():5.1f} ms")  # fmt: skip
    print(f"capture-time error |estimate - glass| with latency_ms = {args.latency_ms:g}:")
    figures = {"decoder": decoder, "frames_count": len(ms), "unreadable_count": unreadable, "decoder_frames_count": health.frames,
               "decoder_dropped_count": health.dropped, "reconnects_count": health.reconnects,
               "glass_to_latest_ms": {"min": float(ms[:, 0].min()), "p50": pct(0, 50), "p90": pct(0, 90), "p99": pct(0, 99),
                                      "max": float(ms[:, 0].max())},
               "capture_time_error_ms": {}}
    for column, name in ((1, "receive - latency"), (2, "stream time (Frame.time)")):
        err = np.abs(ms[:, column])
        print(f"  {name:24s}  p50 {np.percentile(err, 50):5.1f}  p90 {np.percentile(err, 90):5.1f}  "
              f"p99 {np.percentile(err, 99):5.1f} ms")  # fmt: skip
        figures["capture_time_error_ms"][name] = {q: float(np.percentile(err, int(q[1:]))) for q in ("p50", "p90", "p99")}
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
