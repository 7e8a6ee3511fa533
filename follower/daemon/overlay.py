"""The overlay on the camera frame: the approach and state, the estimated head, the command.

One home for what is drawn: `shapes()` says where, in the frame's own pixels; `draw()` paints it with
OpenCV (the demo's camera.mp4) and `annotations()` sends it as foxglove.ImageAnnotations over /frame
(the flight log and the live view).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from follower.core.camera import project

# RGB, 0..1
GREEN, ORANGE, CYAN, YELLOW, WHITE = (0.31, 0.86, 0.31), (1.0, 0.63, 0.24), (0.0, 1.0, 1.0), (1.0, 1.0, 0.0), (1.0, 1.0, 1.0)
ARROW_PX_PER_MS2 = 10.0  # arrow length per m/s^2 of commanded acceleration, in frame pixels


@dataclass(frozen=True)
class Shapes:
    """In frame pixels ((0, 0) the top-left corner; u right, v down)."""

    title: str
    title_colour: tuple[float, float, float]
    head: tuple[float, float, float] | None  # u, v, radius
    arrow: tuple[tuple[float, float], tuple[float, float]] | None  # from, to
    rates: str | None  # "vz +0.10  wz -0.20"


def _field(record: Any, name: str):
    return record.get(name) if isinstance(record, Mapping) else getattr(record, name, None)


def shapes(record: Any, frame_shape=(60, 108)) -> Shapes:
    """The overlay of a TickRecord (or its dict, as logged) over a frame of frame_shape (rows, columns)."""
    height, width = frame_shape[:2]
    state, policy = str(_field(record, "state")), str(_field(record, "policy"))
    pose, command = _field(record, "pose"), _field(record, "command")
    head = None
    if pose is not None and len(pose) >= 3 and all(v is not None for v in pose[:3]):
        uv = project(np.array(pose[:3], dtype=float), width, height)
        if uv is not None and np.all(np.isfinite(uv)):
            head = (uv[0], uv[1], 2.5)
    arrow = rates = None
    if command is not None and len(command) == 4 and all(v is not None for v in command):
        ax, ay, vz, wz = (float(v) for v in command)
        centre = (width / 2.0, height * 5.0 / 6.0)
        # Forward acceleration up, leftward acceleration left, as seen from behind the drone.
        arrow = (centre, (centre[0] - ARROW_PX_PER_MS2 * ay, centre[1] - ARROW_PX_PER_MS2 * ax))
        rates = f"vz {vz:+.2f}  wz {wz:+.2f}"
    return Shapes(f"{policy.upper()}  {state}", GREEN if state == "engaged" else ORANGE, head, arrow, rates)


def draw(image: np.ndarray, record: Any, scale: int = 4) -> np.ndarray:
    """The RGB frame at `scale`x as a BGR image (for cv2.VideoWriter) with the overlay painted on it."""
    import cv2

    s = shapes(record, image.shape)
    big = cv2.resize(image[:, :, ::-1], (image.shape[1] * scale, image.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    height = big.shape[0]

    def bgr(rgb):
        return tuple(int(round(255 * c)) for c in rgb[::-1])

    def px(p):
        return int(p[0] * scale), int(p[1] * scale)

    cv2.putText(big, s.title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, bgr(s.title_colour), 1, cv2.LINE_AA)
    if s.head is not None:
        cv2.circle(big, px(s.head), int(s.head[2] * scale), bgr(CYAN), 1, cv2.LINE_AA)
    if s.arrow is not None:
        cv2.arrowedLine(big, px(s.arrow[0]), px(s.arrow[1]), bgr(YELLOW), 2, cv2.LINE_AA, tipLength=0.3)
        cv2.putText(big, s.rates, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, bgr(WHITE), 1, cv2.LINE_AA)
    return big


def annotations(record: Any, stamp: dict, frame_shape=(60, 108)) -> dict:
    """The overlay as a foxglove.ImageAnnotations message (stamp: {"sec", "nsec"} of its /frame)."""
    s = shapes(record, frame_shape)
    height = frame_shape[0]

    def colour(rgb, a=1.0):
        return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}

    def text(position, value, rgb):
        return {"timestamp": stamp, "position": {"x": position[0], "y": position[1]}, "text": value,
                "font_size": 5.0, "text_color": colour(rgb), "background_color": colour((0, 0, 0), 0.4)}

    none = colour((0, 0, 0), 0.0)
    message = {"circles": [], "points": [], "texts": [text((1.5, 1.5), s.title, s.title_colour)]}
    if s.head is not None:
        u, v, r = s.head
        message["circles"].append({"timestamp": stamp, "position": {"x": u, "y": v}, "diameter": 2 * r,
                                   "thickness": 0.5, "fill_color": none, "outline_color": colour(CYAN)})
    if s.arrow is not None:
        (u0, v0), (u1, v1) = s.arrow
        message["points"].append({"timestamp": stamp, "type": 3, "points": [{"x": u0, "y": v0}, {"x": u1, "y": v1}],
                                  "outline_color": colour(YELLOW), "outline_colors": [], "fill_color": none,
                                  "thickness": 1.0})
        message["texts"].append(text((1.5, height - 6.5), s.rates, WHITE))
    return message
