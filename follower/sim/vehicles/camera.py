"""A simulated vehicle's front camera as a real H.264 stream, with faults to inject.

The world's flight is rendered at 30 frames/s (what the camera saw `camera_latency` ago) at 216x120,
twice the policy's input on each side, as the dataset's frames were rendered before the shared
preprocessing shrank them; the frames go to camera_sender.py beside this file (GStreamer, run by Debian's python3)
on its standard input, which serves them over RTSP (the MAVLink vehicles) or sends them as RTP to a UDP
port described by an SDP file that this writes (the Bebop 2's way: transport "rtp"). The daemon reads
them back like any network camera. With `timecode`, each frame carries its render time (the host's
monotonic clock when it was rendered) in a strip below the picture (follower/video/timecode.py), which
the daemon reads with `[video] timecode = true`.

Faults (`inject`, from the side channel's {"cmd": "fault", "target": "camera", ...}), each for
`seconds` and then gone on their own:

- black     every frame all black (the lights went out, a lens cap)
- corrupt   `kind` "grey" or "green" (the default): every frame one flat colour, what a decoder that
            lost its stream shows; `kind` "noise": random pixels (garbage that still decodes)
- freeze    the server (or RTP sender) is stopped (SIGSTOP) and continued (SIGCONT): no packets,
            connection kept
- kill      the server (or sender) is killed (SIGKILL), and restarted on the same port after `seconds`

A wrong picture size cannot be injected here: the server's caps fix the size, and a size change
mid-stream would reach the daemon rescaled anyway (follower/video/stream.py), then resized to the
policy's input like every frame.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import signal
import time
from pathlib import Path

import cv2
import numpy as np

from follower.video import timecode as timecode_strip

log = logging.getLogger(__name__)

SIZE = (216, 120)  # width, height
SERVER = Path(__file__).resolve().with_name("camera_sender.py")  # a file Debian's python3 runs, not imported
SYSTEM_PYTHON = "/usr/bin/python3"  # python3-gi is Debian's; a virtual environment does not see it

FAULTS = ("black", "corrupt", "freeze", "kill")
FLAT_BGR = {"grey": (128, 128, 128), "green": (0, 160, 0)}  # green: a decoder with no reference picture
CORRUPT_KINDS = (*FLAT_BGR, "noise")
MAX_FAULT_S = 30.0
TRANSPORTS = ("rtsp", "rtp")


def sdp_text(port: int, host: str = "127.0.0.1") -> str:
    """The SDP of an H.264 RTP stream to host:port, as the Bebop's: no sprop-parameter-sets (in band)."""
    return (f"v=0\no=- 0 0 IN IP4 {host}\ns=simulated front camera\nc=IN IP4 {host}\nt=0 0\n"
            f"m=video {port} RTP/AVP 96\na=rtpmap:96 H264/90000\n")


def renderer():
    """A renderer for the stream's frame size."""
    from follower.sim.render import Renderer

    return Renderer(width=SIZE[0], height=SIZE[1], supersample=1)


class CameraStream:
    """Renders `world` (built with `renderer()`) and serves it on rtsp://127.0.0.1:PORT/front, or (transport
    "rtp") sends it as RTP to 127.0.0.1:PORT with the SDP file written at `sdp`."""

    def __init__(self, world, port: int, fps: float = 30.0, path: str = "/front", *, transport: str = "rtsp",
                 sdp: str | Path | None = None, timecode: bool = False):
        if world.flight.renderer is None:
            raise ValueError("the world has no renderer: build it with renderer=camera.renderer()")
        if transport not in TRANSPORTS:
            raise ValueError(f"camera transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
        if transport == "rtp" and sdp is None:
            raise ValueError("an RTP camera needs the path of the SDP file to write (--sdp PATH)")
        if not SERVER.exists() or not shutil.which(SYSTEM_PYTHON):
            raise FileNotFoundError(f"the camera's sender needs {SERVER} and {SYSTEM_PYTHON} (make system-deps)")
        self.world = world
        self.port = port
        self.fps = fps
        self.path = path
        self.transport = transport
        self.sdp = Path(sdp) if sdp is not None else None
        self.timecode = timecode
        self.size = (SIZE[0], SIZE[1] + (timecode_strip.STRIP_ROWS if timecode else 0))  # what is sent
        self.what = "RTSP server" if transport == "rtsp" else "RTP sender"
        if self.sdp is not None:
            self._write_sdp()  # now, so that a bad path fails at start and the daemon can open it early
        self.url: str | None = None
        self.frames = 0  # frames handed to the server
        self.dropped = 0  # frames the server did not take in time
        self.starts = 0  # times the server was started (more than 1 after a "kill")
        self.ready = asyncio.Event()
        self.fault: str | None = None  # the fault in force, e.g. "corrupt noise"
        self._proc: asyncio.subprocess.Process | None = None
        self._fault_task: asyncio.Task | None = None
        self._restart_at: float | None = None  # loop time at which a killed server starts again
        self._rng = np.random.default_rng(0)

    def _write_sdp(self) -> None:
        partial = self.sdp.with_name(self.sdp.name + ".partial")
        partial.write_text(sdp_text(self.port))
        os.replace(partial, self.sdp)  # a reader never sees half a file

    # -- serving -------------------------------------------------------------------------------

    async def run(self) -> None:
        """Serve until cancelled. A server that exits on its own ends this with an error; one killed
        by the "kill" fault is started again on the same port."""
        loop = asyncio.get_running_loop()
        where = ["--port", str(self.port), "--path", self.path] if self.transport == "rtsp" else ["--udp", str(self.port)]
        while True:
            proc = self._proc = await asyncio.create_subprocess_exec(
                SYSTEM_PYTHON, str(SERVER), "--stdin", "--size", f"{self.size[0]}x{self.size[1]}",
                "--fps", str(round(self.fps)), *where,
                stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
            try:
                line = (await asyncio.wait_for(proc.stdout.readline(), timeout=20.0)).decode().split()
                if len(line) != 2 or line[0] != "ready":
                    raise RuntimeError(f"the {self.what} did not start (said {' '.join(line)!r})")
                self.url = line[1]
                self.starts += 1
                self.ready.set()
                await self._stream(proc)
            finally:
                await self._stop(proc)
            if self._restart_at is None:
                raise RuntimeError(f"the {self.what} exited on its own (status {proc.returncode})")
            await asyncio.sleep(max(0.0, self._restart_at - loop.time()))
            self._restart_at = None

    async def _stop(self, proc) -> None:
        if proc.returncode is None:
            try:
                proc.send_signal(signal.SIGCONT)  # a frozen server cannot act on SIGTERM
                proc.terminate()
                await asyncio.wait_for(proc.wait(), timeout=5.0)
            except asyncio.TimeoutError:
                proc.kill()
                await proc.wait()
            except ProcessLookupError:
                pass

    async def _stream(self, proc) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.fps
        next_frame = loop.time()
        while proc.returncode is None:
            w = self.world
            w.step_to(w.now())
            rendered = time.monotonic()  # the render time the strip carries: the host's clock, as the daemon's
            _, rgb = w.flight.render_delayed()
            if proc.stdin.transport.get_write_buffer_size() > 0:
                # The server has not taken the last frame (frozen, or slow): drop this one rather than
                # queue it, so that no backlog of old pictures goes out later with fresh timestamps.
                self.dropped += 1
            else:
                try:
                    picture = self._picture(rgb)
                    if self.timecode:
                        picture = timecode_strip.stamp(picture, rendered)
                    proc.stdin.write(picture.tobytes())
                    await asyncio.wait_for(proc.stdin.drain(), timeout=period)
                    self.frames += 1
                except asyncio.TimeoutError:
                    self.dropped += 1  # a stalled server must not stall the vehicle
                except (BrokenPipeError, ConnectionResetError):
                    await proc.wait()  # the server died (or was killed)
                    return
            next_frame += period
            await asyncio.sleep(max(0.0, next_frame - loop.time()))

    def _picture(self, rgb: np.ndarray) -> np.ndarray:
        """The BGR frame to send: the rendered one, or what the fault in force makes of it."""
        if self.fault == "black":
            return np.zeros_like(rgb)
        if self.fault == "corrupt noise":
            return self._rng.integers(0, 256, rgb.shape, dtype=np.uint8)
        if self.fault is not None and self.fault.startswith("corrupt "):
            return np.full_like(rgb, FLAT_BGR[self.fault.split()[1]])
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)

    # -- faults --------------------------------------------------------------------------------

    def inject(self, fault: str, request: dict) -> tuple[bool, str]:
        """Start `fault` for request["seconds"] (default 1) and return at once; the fault ends on its own."""
        seconds = request.get("seconds", 1.0)
        if fault not in FAULTS:
            return False, f"unknown camera fault {fault!r}; one of {', '.join(FAULTS)}"
        if not isinstance(seconds, (int, float)) or isinstance(seconds, bool) or not 0 < seconds <= MAX_FAULT_S:
            return False, f"seconds must be a number in (0, {MAX_FAULT_S:g}], got {seconds!r}"
        kind = request.get("kind", "green")
        if fault == "corrupt" and kind not in CORRUPT_KINDS:
            return False, f"corrupt kind must be one of {', '.join(CORRUPT_KINDS)}, got {kind!r}"
        proc = self._proc
        if proc is None or proc.returncode is not None or not self.ready.is_set():
            return False, f"the camera's {self.what} is not running"
        if self._fault_task is not None and not self._fault_task.done():
            return False, f"a camera fault is already in force: {self.fault}"
        name = f"corrupt {kind}" if fault == "corrupt" else fault
        self.fault = name
        self._fault_task = asyncio.get_running_loop().create_task(self._run_fault(fault, seconds, proc))
        what = {
            "black": "frames all black",
            "corrupt": f"corrupt frames ({kind})",
            "freeze": f"{self.what} (pid {proc.pid}) stopped",
            "kill": f"{self.what} (pid {proc.pid}) killed, restarting on port {self.port}",
        }[fault]
        log.info("camera fault: %s for %g s", name, seconds)
        return True, f"{what} for {seconds:g} s"

    async def _run_fault(self, fault: str, seconds: float, proc) -> None:
        loop = asyncio.get_running_loop()
        try:
            if fault == "freeze":
                proc.send_signal(signal.SIGSTOP)
                try:
                    await asyncio.sleep(seconds)
                finally:
                    if proc.returncode is None:
                        proc.send_signal(signal.SIGCONT)
            elif fault == "kill":
                self._restart_at = loop.time() + seconds
                self.ready.clear()
                proc.kill()
                # The fault lasts until the new server is listening (bounded: run() fails otherwise).
                await asyncio.wait_for(self.ready.wait(), timeout=seconds + 30.0)
            else:
                await asyncio.sleep(seconds)
        except (ProcessLookupError, asyncio.TimeoutError):
            pass
        finally:
            self.fault = None
