#!/usr/bin/python3
"""The simulated cameras' GStreamer senders on loopback, for the video tests, the benchmarks and the
simulated vehicles: an RTSP server, or (--udp) an RTP sender to a UDP port, as the Bebop 2 streams.

    /usr/bin/python3 follower/sim/vehicles/camera_sender.py --port 8554 --path /front                 # test pattern
    producer | /usr/bin/python3 follower/sim/vehicles/camera_sender.py --stdin --size 640x480 --fps 30  # raw BGR frames
    producer | /usr/bin/python3 follower/sim/vehicles/camera_sender.py --stdin --udp 55004              # RTP to 127.0.0.1:55004

Run it with Debian's python3: python3-gi is not visible from a virtual environment. H.264 with x264's
zero-latency tuning, the same encoder for both. RTSP: every client gets its own pipeline, so its
encoder starts with a key frame and a reconnecting client sees a picture at once. RTP: one pipeline
that sends whether anyone listens or not (a receiver that joins waits for the next key frame, within a
second; SPS/PPS come in band, none in the SDP, as from the Bebop). Prints "ready rtsp://127.0.0.1:PORT/PATH"
(--port 0 picks a free port) or "ready rtp://127.0.0.1:PORT" once sending; exits on SIGTERM or SIGINT,
and at the end of stdin with --stdin.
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
    parser.add_argument("--udp", type=int, metavar="PORT", help="send RTP to 127.0.0.1:PORT instead of serving RTSP")
    args = parser.parse_args()
    if not 0 <= args.port < 65536:
        parser.error(f"--port must be 0..65535, got {args.port}")
    if args.udp is not None and not 0 < args.udp < 65536:
        parser.error(f"--udp must be 1..65535, got {args.udp}")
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
    if args.udp is not None:
        send_rtp(f"{source} ! {encoder(args.fps)} ! udpsink host={HOST} port={args.udp} sync=false async=false",
                 args, width, height, loop)
        return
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
        sys.exit(f"camera_sender: cannot listen on {HOST}:{args.port}")

    run_until_signal(loop, f"ready rtsp://{HOST}:{server.get_bound_port()}{args.path}")


def send_rtp(launch, args, width, height, loop):
    """One pipeline from the source to udpsink, playing until a signal, the end of stdin or an error."""
    pipeline = Gst.parse_launch(launch)
    if args.stdin:
        feed = StdinFeed(width, height, on_eof=loop.quit)
        feed.sources.add(pipeline.get_by_name("feed"))
    bus = pipeline.get_bus()
    bus.add_signal_watch()
    failed = []

    def on_error(_bus, message):
        failed.append(message.parse_error()[0].message)
        loop.quit()

    bus.connect("message::error", on_error)
    if pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
        sys.exit(f"camera_sender: cannot start the RTP pipeline to {HOST}:{args.udp}")
    if args.stdin:
        threading.Thread(target=feed.read_forever, name="stdin", daemon=True).start()
    run_until_signal(loop, f"ready rtp://{HOST}:{args.udp}", failed)


def run_until_signal(loop, ready, failed=()):
    def stop():
        loop.quit()
        return GLib.SOURCE_REMOVE

    for signum in (signal.SIGTERM, signal.SIGINT):
        GLib.unix_signal_add(GLib.PRIORITY_HIGH, signum, stop)

    print(ready, flush=True)
    loop.run()
    if failed:
        print(f"camera_sender: {failed[0]}", file=sys.stderr, flush=True)
    # The stdin reader may be blocked in read(): interpreter shutdown would wait on (and abort over)
    # its buffer's lock, so leave without it.
    sys.stdout.flush()
    os._exit(1 if failed else 0)


if __name__ == "__main__":
    main()
