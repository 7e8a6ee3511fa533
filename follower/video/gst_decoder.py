#!/usr/bin/python3
"""The GStreamer decoder of follower.video.stream (video.decoder = "gstreamer"): decodes one RTSP URL or
SDP file and writes each picture to stdout as raw BGR, behind a fixed header.

    /usr/bin/python3 follower/video/gst_decoder.py --kind rtsp --url rtsp://127.0.0.1:8554/front

Run with Debian's python3 (python3-gi is not visible from a virtual environment); the daemon starts
it, one process per open. Why GStreamer: rtph264depay hands the decoder each picture as soon as its
last RTP packet (the marker bit) is in, where FFmpeg's H.264 parser closes a picture only when the
next one starts: a whole frame period (33 ms at 30 fps) less latency (bench/video_latency.py).
No jitter buffer (latency=0), one decoder thread, no sync to a clock, one picture queued at most.

Per picture on stdout: HEADER (magic, width, height, the stream's presentation time in ns or -1, and
the CLOCK_MONOTONIC time the depayloader handed over its last packet) then width*height*3 bytes.
Errors and the end of the stream: one line on stderr, exit status 1 (0 on SIGTERM).

`--check`: exit 0 if every element the pipelines use is installed, else 1 with the missing ones named.
"""

import argparse
import os
import signal
import struct
import sys
import time

try:
    import gi

    gi.require_version("Gst", "1.0")
    from gi.repository import Gst  # noqa: E402
except (ImportError, ValueError) as exc:  # no python3-gi, or no GStreamer 1.0 for it
    print(f"GStreamer for Python is not installed ({exc}): Debian's python3-gi and gir1.2-gstreamer-1.0",
          file=sys.stderr)
    sys.exit(1)

ELEMENTS = ("rtspsrc", "filesrc", "sdpdemux", "rtph264depay", "avdec_h264", "videoconvert", "appsink")

HEADER = struct.Struct("<4sIIqd")  # follower.video.stream reads the same
MAGIC = b"FRM1"


def pipeline_text(kind: str, url: str) -> str:
    if kind == "rtsp":
        source = f'rtspsrc location="{url}" latency=0 protocols=tcp'
    else:
        source = f'filesrc location="{url}" ! sdpdemux latency=0'
    return (f"{source} ! rtph264depay name=depay wait-for-keyframe=true request-keyframe=true "
            "! avdec_h264 max-threads=1 output-corrupt=false ! videoconvert "
            "! video/x-raw,format=BGR ! appsink name=out sync=false max-buffers=1 drop=false emit-signals=false")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=("rtsp", "sdp"))
    parser.add_argument("--url")
    parser.add_argument("--check", action="store_true", help="are the elements installed?")
    args = parser.parse_args()

    Gst.init(None)
    if args.check:
        missing = [name for name in ELEMENTS if Gst.ElementFactory.find(name) is None]
        if missing:
            print(f"GStreamer elements missing: {', '.join(missing)}", file=sys.stderr)
        return 1 if missing else 0
    if args.kind is None or args.url is None:
        parser.error("--kind and --url are needed to decode")
    pipeline = Gst.parse_launch(pipeline_text(args.kind, args.url))
    depayloaded: dict[int, float] = {}  # pts -> when the depayloader let the picture go

    def on_depayloaded(pad, info):
        buffer = info.get_buffer()
        depayloaded[buffer.pts] = time.monotonic()
        if len(depayloaded) > 64:
            depayloaded.pop(next(iter(depayloaded)))
        return Gst.PadProbeReturn.OK

    pipeline.get_by_name("depay").get_static_pad("src").add_probe(Gst.PadProbeType.BUFFER, on_depayloaded)
    sink = pipeline.get_by_name("out")
    out = sys.stdout.buffer
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    bus = pipeline.get_bus()
    parent = os.getppid()
    pipeline.set_state(Gst.State.PLAYING)
    try:
        while not stopping and os.getppid() == parent:  # a daemon killed outright leaves no decoder behind
            sample = sink.emit("try-pull-sample", 100 * Gst.MSECOND)
            if sample is None:
                message = bus.pop_filtered(Gst.MessageType.ERROR | Gst.MessageType.EOS)
                if message is not None:
                    if message.type == Gst.MessageType.EOS:
                        print("stream ended", file=sys.stderr, flush=True)
                    else:
                        error, _ = message.parse_error()
                        print(f"gstreamer: {error.message}", file=sys.stderr, flush=True)
                    return 1
                continue
            caps = sample.get_caps().get_structure(0)
            buffer = sample.get_buffer()
            ok, data = buffer.map(Gst.MapFlags.READ)
            if not ok:
                continue
            try:
                pts = buffer.pts if buffer.pts != Gst.CLOCK_TIME_NONE else -1
                out.write(HEADER.pack(MAGIC, caps.get_value("width"), caps.get_value("height"), pts,
                                      depayloaded.get(buffer.pts, float("nan"))))
                out.write(data.data)
                out.flush()
            finally:
                buffer.unmap(data)
    except (BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        pipeline.set_state(Gst.State.NULL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
