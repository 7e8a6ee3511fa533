"""FFmpeg's and OpenCV's own messages as our log lines.

The decoders are native code that writes to file descriptor 2 directly ("[h264 @ 0x...] error while
decoding MB", "[ WARN:0@0.006] global cap.cpp:212 open VIDEOIO(FFMPEG): ..."): in the journal those
lines have no logger name or level, and `follower -q` cannot silence them. route_native_stderr()
points descriptor 2 at a pipe whose lines a thread logs through "follower.video.native" (WARNING for
warnings and errors, INFO otherwise), and gives Python's own sys.stderr the real stderr, so our log
lines and tracebacks go where they went before (and never round the pipe again).
"""

from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger("follower.video.native")
_routed = False


def level_of(line: str) -> int:
    text = line.lower()
    if "[ error" in text or "[error" in text or "fatal" in text:
        return logging.ERROR
    if "warn" in text or "error" in text or "failed" in text:
        return logging.WARNING
    return logging.INFO


def route_native_stderr() -> bool:
    """Route descriptor 2 through logging for the rest of the process (once; call it before logging
    handlers are made, so that theirs write to the new sys.stderr). False where stderr is not
    descriptor 2 (a test's capture): nothing is changed."""
    global _routed
    try:
        if _routed or sys.stderr.fileno() != 2:
            return False
    except (AttributeError, OSError, ValueError):
        return False
    sys.stderr.flush()
    real = os.dup(2)
    sys.stderr = os.fdopen(real, "w", buffering=1, encoding=sys.stderr.encoding or "utf-8", errors="backslashreplace")
    read, write = os.pipe()
    os.dup2(write, 2)
    os.close(write)
    threading.Thread(target=_pump, args=(read,), name="native stderr", daemon=True).start()
    _routed = True
    return True


def _pump(fd: int) -> None:
    with os.fdopen(fd, "rb") as pipe:
        for raw in pipe:
            line = raw.decode("utf-8", "backslashreplace").rstrip()
            if line:
                log.log(level_of(line), "%s", line)
