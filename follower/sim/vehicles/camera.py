"""A simulated vehicle's front camera as a real H.264 RTSP stream.

The world's flight is rendered at 30 frames/s (what the camera saw `camera_latency` ago) at 216x120,
twice the policy's input on each side, as the dataset's frames were rendered before the shared
preprocessing shrank them; the frames go to scripts/rtsp_server.py (GStreamer, run by Debian's python3)
on its standard input, and the daemon reads them back over RTSP like any network camera.
"""

from __future__ import annotations

import asyncio
import logging
import shutil
from pathlib import Path

import cv2

log = logging.getLogger(__name__)

SIZE = (216, 120)  # width, height
SERVER = Path(__file__).resolve().parents[3] / "scripts" / "rtsp_server.py"
SYSTEM_PYTHON = "/usr/bin/python3"  # python3-gi is Debian's; a virtual environment does not see it


def renderer():
    """A renderer for the stream's frame size."""
    from follower.sim.render import Renderer

    return Renderer(width=SIZE[0], height=SIZE[1], supersample=1)


class CameraStream:
    """Renders `world` (built with `renderer()`) and serves it on rtsp://127.0.0.1:PORT/front."""

    def __init__(self, world, port: int, fps: float = 30.0, path: str = "/front"):
        if world.flight.renderer is None:
            raise ValueError("the world has no renderer: build it with renderer=camera.renderer()")
        if not SERVER.exists() or not shutil.which(SYSTEM_PYTHON):
            raise FileNotFoundError(f"the RTSP server needs {SERVER} and {SYSTEM_PYTHON} (make system-deps)")
        self.world = world
        self.port = port
        self.fps = fps
        self.path = path
        self.url: str | None = None
        self.frames = 0  # frames handed to the server
        self.dropped = 0  # frames the server did not take in time
        self.ready = asyncio.Event()

    async def run(self) -> None:
        proc = await asyncio.create_subprocess_exec(
            SYSTEM_PYTHON, str(SERVER), "--stdin", "--size", f"{SIZE[0]}x{SIZE[1]}", "--fps", str(round(self.fps)),
            "--port", str(self.port), "--path", self.path,
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
        try:
            line = (await asyncio.wait_for(proc.stdout.readline(), timeout=20.0)).decode().split()
            if len(line) != 2 or line[0] != "ready":
                raise RuntimeError(f"the RTSP server did not start (said {' '.join(line)!r})")
            self.url = line[1]
            self.ready.set()
            await self._stream(proc)
        finally:
            if proc.returncode is None:
                proc.terminate()
                try:
                    await asyncio.wait_for(proc.wait(), timeout=5.0)
                except asyncio.TimeoutError:
                    proc.kill()

    async def _stream(self, proc) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.fps
        next_frame = loop.time()
        while proc.returncode is None:
            w = self.world
            w.step_to(w.now())
            _, rgb = w.flight.render_delayed()
            proc.stdin.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).tobytes())
            try:
                await asyncio.wait_for(proc.stdin.drain(), timeout=period)
                self.frames += 1
            except asyncio.TimeoutError:
                self.dropped += 1  # a stalled server must not stall the vehicle
            next_frame += period
            await asyncio.sleep(max(0.0, next_frame - loop.time()))
