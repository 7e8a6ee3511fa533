#!/usr/bin/python3
"""A GStreamer RTSP server on loopback, for the video tests, the benchmarks and the simulated vehicles.

    /usr/bin/python3 scripts/rtsp_server.py --port 8554 --path /front                 # test pattern
    producer | /usr/bin/python3 scripts/rtsp_server.py --stdin --size 640x480 --fps 30  # raw BGR frames

Run it with Debian's python3: python3-gi is not visible from a virtual environment. H.264 with x264's
zero-latency tuning. Every client gets its own pipeline, so its encoder starts with a key frame and a
reconnecting client sees a picture at once. Prints "ready rtsp://127.0.0.1:PORT/PATH" once listening
(--port 0 picks a free port); exits on SIGTERM or SIGINT, and at the end of stdin with --stdin.
"""

import argparse
import os
import signal
import sys
import threading

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstRtspServer", "1.0")
from gi.repository import GLib, Gst, GstRtspServer  # noqa: E402

HOST = "127.0.0.1"  # loopback only: this is a test fixture, not a camera


def parse_size(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, got {text!r}") from None
    if not (16 <= width <= 4096 and 16 <= height <= 4096 and width % 2 == 0 and height % 2 == 0):
        raise argparse.ArgumentTypeError(f"size must be even, 16..4096 on each side, got {text!r}")
    return width, height


def encoder(fps):
    # One slice per picture (threads=1): OpenCV's FFmpeg backend silently decodes only part of each
    # picture of a multi-slice RTP stream (what zerolatency's sliced threads make; measured, see
    # follower/video/stream.py). One key frame a second bounds how long a decoder that lost packets
    # shows a broken picture; config-interval=-1 repeats SPS/PPS before every key frame.
    return (
        f"x264enc tune=zerolatency speed-preset=ultrafast threads=1 key-int-max={fps} "
        "! video/x-h264,profile=constrained-baseline ! rtph264pay name=pay0 pt=96 config-interval=-1"
    )


class StdinFeed:
    """Reads raw BGR frames from stdin and pushes each into every client's appsrc (none: dropped)."""

    def __init__(self, width, height, on_eof):
        self.frame_bytes = width * height * 3
        self.on_eof = on_eof
        self.sources = set()
        self.lock = threading.Lock()

    def attach(self, media):
        appsrc = media.get_element().get_by_name("feed")
        with self.lock:
            self.sources.add(appsrc)
        media.connect("unprepared", lambda _media: self.detach(appsrc))

    def detach(self, appsrc):
        with self.lock:
            self.sources.discard(appsrc)

    def read_forever(self):
        stream = sys.stdin.buffer
        while True:
            frame = stream.read(self.frame_bytes)
            if len(frame) < self.frame_bytes:
                GLib.idle_add(self.on_eof)
                return
            with self.lock:
                sources = list(self.sources)
            for appsrc in sources:  # a buffer of its own each: do-timestamp writes its time into it
                appsrc.emit("push-buffer", Gst.Buffer.new_wrapped(frame))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", type=int, default=8554, help="TCP port on 127.0.0.1 (0: any free one)")
    parser.add_argument("--path", default="/front", help="mount point, e.g. /front")
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="WxH (default 640x480)")
    parser.add_argument("--fps", type=int, default=30, choices=range(1, 121), metavar="1..120")
    parser.add_argument("--stdin", action="store_true", help="serve raw BGR frames read from stdin")
    parser.add_argument("--pattern", default="ball", help="videotestsrc pattern without --stdin (default ball)")
    args = parser.parse_args()
    if not 0 <= args.port < 65536:
        parser.error(f"--port must be 0..65535, got {args.port}")
    if not args.path.startswith("/"):
        parser.error(f"--path must start with '/', got {args.path!r}")

    Gst.init(None)
    width, height = args.size
    raw = f"video/x-raw,width={width},height={height},framerate={args.fps}/1"
    if args.stdin:
        # A stalled client must not grow a queue: like a camera, keep the newest frames only.
        source = (
            "appsrc name=feed is-live=true format=time do-timestamp=true max-buffers=2 leaky-type=downstream "
            f"caps={raw},format=BGR ! videoconvert"
        )
    else:
        source = f"videotestsrc is-live=true pattern={args.pattern} ! {raw} ! videoconvert"

    loop = GLib.MainLoop()
    factory = GstRtspServer.RTSPMediaFactory()
    factory.set_launch(f"( {source} ! {encoder(args.fps)} )")
    if args.stdin:
        feed = StdinFeed(width, height, on_eof=loop.quit)
        factory.connect("media-configure", lambda _factory, media: feed.attach(media))
        threading.Thread(target=feed.read_forever, name="stdin", daemon=True).start()

    server = GstRtspServer.RTSPServer()
    server.set_address(HOST)
    server.set_service(str(args.port))
    server.get_mount_points().add_factory(args.path, factory)
    if server.attach(None) == 0:
        sys.exit(f"rtsp_server: cannot listen on {HOST}:{args.port}")

    def stop():
        loop.quit()
        return GLib.SOURCE_REMOVE

    for signum in (signal.SIGTERM, signal.SIGINT):
        GLib.unix_signal_add(GLib.PRIORITY_HIGH, signum, stop)

    print(f"ready rtsp://{HOST}:{server.get_bound_port()}{args.path}", flush=True)
    loop.run()
    # The stdin reader may be blocked in read(): interpreter shutdown would wait on (and abort over)
    # its buffer's lock, so leave without it.
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
