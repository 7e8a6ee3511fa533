"""What the daemon publishes, per tick: one home for the topic names, their schemas and their encoding.

The MCAP flight log and the live view (Foxglove WebSocket) carry the same channels, encoded here
once per tick, so a Foxglove layout made for one opens the other:

- /tick         every tick: the TickRecord (times and ages of the inputs, the policy's raw and
                intermediate outputs, the fenced command and why it is what it is, supervisor state and
                reasons, the frame's verdict, link health).
- /transition   supervisor transitions (time, source, target, reason, and the event that made it).
- /frame        the 108x60 RGB camera frame as foxglove.CompressedImage (JPEG).
- /annotations  the estimated head and the command drawn over /frame, as foxglove.ImageAnnotations
                (the same shapes the demo draws on camera.mp4: follower.daemon.overlay).

All are JSON messages with JSON schemas (message encoding "json", schema encoding "jsonschema").
"""

from __future__ import annotations

import base64
import json
from typing import Any, Mapping

import numpy as np

from follower.core.supervisor import CommandSource
from follower.daemon.jsonable import dumps, plain

TICK, TRANSITION, FRAME, ANNOTATIONS = "/tick", "/transition", "/frame", "/annotations"
# Not a channel: (METADATA + name, JSON object) becomes an MCAP metadata record in the flight log (what is
# only known once flying, e.g. the vehicle's firmware); the live view has no such record and skips it.
METADATA = "metadata:"
FRAME_ID = "camera"

_NUMBERS = {"type": "array", "items": {"type": ["number", "null"]}}
TICK_SCHEMA = {
    "title": "follower.Tick",
    "description": "One control tick; times in seconds on the daemon's clock, SI units, null = not finite",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "time": {"type": "number", "description": "tick time"},
        "frame_time": {"type": ["number", "null"]},
        "frame_seq": {"type": ["integer", "null"], "description": "the frame's sequence number"},
        "frame_age": {"type": ["number", "null"]},
        "frame_received": {"type": ["number", "null"], "description": "when the frame was decoded in our process"},
        "frame_arrived": {"type": ["number", "null"],
                          "description": "when the frame's last packet was in, before decoding (where the decoder says)"},
        "odometry_time": {"type": ["number", "null"]},
        "odometry_age": {"type": ["number", "null"]},
        "odom": {**_NUMBERS, "description": "odometry fed to the policy (vx, vy)"},
        "policy": {"type": "string", "description": "active policy"},
        "raw": {**_NUMBERS, "description": "policy output (ax, ay, vz, wz)"},
        "pose": {**_NUMBERS, "description": "estimated head pose (x, y, z, theta), A1/A3"},
        "command": {**_NUMBERS, "description": "fenced command sent (ax, ay, vz, wz)"},
        "sent": {"type": ["object", "null"],
                 "description": "the setpoint as the link sent it to the vehicle (MAVLink: type and fields)"},
        "state": {"type": "string"},
        "output": {"type": "string"},
        "faults": {"type": "array", "items": {"type": "string"}},
        "reason": {"type": "string"},
        "command_source": {"type": "string", "enum": [c.value for c in CommandSource],
                           "description": "why the command is what it is: nothing sent, landing, the policy's, the "
                                          "policy's limited by the fence, the fence's hover, the supervisor's hold, "
                                          "no policy output"},
        "frame_reason": {"type": ["string", "null"],
                         "description": "why the frame is black or corrupt (the supervisor's verdict); null: it is fine"},
        "inference_ms": {"type": ["number", "null"]},
        "inference_cpu_ms": {"type": ["number", "null"],
                             "description": "the inference thread's CPU time for the step; far below inference_ms: it waited"},
        "link": {"type": "string", "description": "vehicle link: connecting, connected, lost"},
        "vehicle_mode": {"type": ["string", "null"], "description": "the vehicle's flight mode"},
        "late_ms": {"type": "number",
                    "description": "how late the tick started after it was due (its frame's arrival, or the watchdog), ms"},
        "sent_time": {"type": "number", "description": "when the command (or nothing) went out"},
        "gc_ms": {"type": "number", "description": "time the garbage collector ran since the previous tick, ms"},
        "gc_generation": {"type": ["integer", "null"], "description": "the highest generation it collected"},
        "battery_pct": {"type": ["number", "null"], "description": "the vehicle's battery, as it reports it, %"},
        "vehicle_says": {"type": "array", "items": {"type": "string"},
                         "description": "what the vehicle said since the previous tick (SEVERITY: text)"},
    },
    "additionalProperties": True,
}
TRANSITION_SCHEMA = {
    "title": "follower.Transition",
    "type": "object",
    "properties": {
        "time": {"type": "number"},
        "source": {"type": "string"},
        "target": {"type": "string"},
        "reason": {"type": "string"},
        "event": {"type": ["string", "null"], "description": "what made it: a request (engage, hold, land, release) "
                                                              "or what a tick found (fault, latch, clear, landed, ...)"},
    },
    "additionalProperties": True,
}
# Foxglove's well-known schemas, in their JSON form (bytes are base64 strings).
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_POINT = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_COLOR = {"type": "object", "properties": {c: {"type": "number", "minimum": 0, "maximum": 1} for c in "rgba"}}
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
IMAGE_ANNOTATIONS_SCHEMA = {
    "title": "foxglove.ImageAnnotations",
    "type": "object",
    "properties": {
        "circles": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "position": _POINT, "diameter": {"type": "number"}, "thickness": {"type": "number"},
            "fill_color": _COLOR, "outline_color": _COLOR}}},
        "points": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "type": {"type": "integer", "description": "1 points, 2 line loop, 3 line strip, 4 line list"},
            "points": {"type": "array", "items": _POINT}, "outline_color": _COLOR,
            "outline_colors": {"type": "array", "items": _COLOR}, "fill_color": _COLOR, "thickness": {"type": "number"}}}},
        "texts": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "position": _POINT, "text": {"type": "string"}, "font_size": {"type": "number"},
            "text_color": _COLOR, "background_color": _COLOR}}},
    },
}

SCHEMAS: dict[str, dict] = {TICK: TICK_SCHEMA, TRANSITION: TRANSITION_SCHEMA, FRAME: COMPRESSED_IMAGE_SCHEMA,
                            ANNOTATIONS: IMAGE_ANNOTATIONS_SCHEMA}
IMAGE_TOPICS = (FRAME, ANNOTATIONS)  # only where frames are recorded


def topics(frames: bool = True) -> tuple[str, ...]:
    """The channels of a log or view, in order."""
    return tuple(t for t in SCHEMAS if frames or t not in IMAGE_TOPICS)


def schema_bytes(topic: str) -> bytes:
    return json.dumps(SCHEMAS[topic]).encode()


def _stamp(log_time_ns: int) -> dict:
    sec, nsec = divmod(int(log_time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def encode_tick(record: Mapping[str, Any]) -> bytes:
    return dumps(record)


def encode_transition(transition: Any) -> bytes:
    """A follower.core.supervisor.Transition or a dict (its event left out where it has none)."""
    value = plain(transition)
    if isinstance(value, dict) and value.get("event", "") is None:
        del value["event"]
    return dumps(value)


# The logged frame is what `follower replay` feeds a policy. At 108x60, JPEG's default 4:2:0 chroma
# halves the colour resolution: quality 90 moved A2's replayed ax and ay by 0.06-0.08 m/s² on the
# test users' frames; 4:4:4 at 95 by 0.02, for 3.0 KB a frame instead of 2.0 (docs/operations.md).
JPEG_QUALITY = 95


def encode_frame(frame: Any, log_time_ns: int, quality: int = JPEG_QUALITY) -> bytes | None:
    """The frame as a CompressedImage message (JPEG, full-resolution chroma), or None if it is not an
    RGB uint8 image."""
    import cv2

    if not (isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3
            and frame.shape[2] == 3 and frame.shape[0] > 0 and frame.shape[1] > 0):
        return None
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(frame[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality,
                            cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444])
    if not ok:
        return None
    return dumps({"timestamp": _stamp(log_time_ns), "frame_id": FRAME_ID,
                  "data": base64.b64encode(jpeg.tobytes()).decode(), "format": "jpeg"})


def encode_annotations(record: Mapping[str, Any], log_time_ns: int, frame_shape=(60, 108)) -> bytes:
    """The overlay of this tick over a frame of frame_shape (rows, columns)."""
    from follower.daemon.overlay import annotations

    return dumps(annotations(record, _stamp(log_time_ns), frame_shape))


def encode_tick_messages(record: Mapping[str, Any], frame: Any, log_time_ns: int, quality: int = JPEG_QUALITY,
                         transitions=(), on_bad_frame=None) -> list[tuple[str, bytes]]:
    """One tick's messages, (topic, data) in order: its transitions, /tick, and with a frame (None:
    no frame, or frames off) /frame and /annotations. A frame that is not an RGB uint8 image is left
    out (on_bad_frame() is called): a corrupt frame is the supervisor's business, not the log's."""
    messages = [(TRANSITION, encode_transition(tr)) for tr in transitions]
    messages.append((TICK, encode_tick(record)))
    if frame is not None:
        image = encode_frame(frame, log_time_ns, quality)
        if image is None:
            if on_bad_frame is not None:
                on_bad_frame()
        else:
            messages += [(FRAME, image), (ANNOTATIONS, encode_annotations(record, log_time_ns, frame.shape))]
    return messages


def decode(topic: str, data: bytes, decode_frames: bool = True) -> Any:
    """A message back: a dict, or for /frame (decode_frames) the RGB uint8 image."""
    value = json.loads(data)
    if topic == FRAME and decode_frames:
        import cv2

        jpeg = np.frombuffer(base64.b64decode(value["data"]), np.uint8)
        bgr = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        return np.ascontiguousarray(bgr[..., ::-1])
    return value
