"""The contract between the world's motion (person, drone, acquisition) and its renderer.

Motion code produces a `Snapshot` per frame; the renderer turns it into a 108x60 RGB image. Both use
`head_centre` (where the head is, hence the pose label) and `project` (where it lands in the image),
so a label and the pixels it describes can never disagree.

World frame: x, y on the floor, z up, metres; yaw counter-clockwise from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from follower.core.camera import CAMERA_HFOV_DEG, focal_length_px
from follower.core.types import IMAGE_SHAPE, world_to_yaw, wrap_angle

RGB = tuple[float, float, float]  # each in [0, 1]

HEAD_RADIUS = 0.11  # m, the head is drawn as an ellipsoid of about this radius
HEAD_BELOW_TOP = 0.12  # m from the top of the head (the person's height) to the head's centre
CROUCH_DROP = 0.55  # m the head drops in a full crouch


@dataclass(frozen=True)
class PersonLook:
    """A person's appearance; fixed for a session."""

    height: float  # m, floor to top of head, 1.60-1.97
    width: float  # m, shoulder width
    skin: RGB
    hair: RGB
    shirt: RGB
    trousers: RGB
    headwear: str = "none"  # "none" | "cap" | "headband" | "beanie"
    headwear_color: RGB = (0.05, 0.05, 0.05)


@dataclass(frozen=True)
class PersonState:
    """A person's pose at one instant."""

    x: float  # m, world position of the body's vertical axis
    y: float
    body_yaw: float  # rad, world facing of the torso
    head_yaw: float  # rad, world facing of the face (torso + neck turn)
    crouch: float = 0.0  # 0 standing .. 1 full crouch
    head_pitch: float = 0.0  # rad, > 0 looking down (drawn only: the pose label is the head's centre and yaw)
    head_roll: float = 0.0  # rad, > 0 tilted towards the right shoulder


def head_centre(look: PersonLook, state: PersonState) -> np.ndarray:
    """World (x, y, z) of the head's centre: the point the pose labels refer to."""
    z = look.height - HEAD_BELOW_TOP - CROUCH_DROP * float(np.clip(state.crouch, 0.0, 1.0))
    return np.array([state.x, state.y, z])


@dataclass(frozen=True)
class CameraState:
    """The drone's front camera, digitally stabilised: level, looking along the drone's yaw."""

    x: float
    y: float
    z: float
    yaw: float


@dataclass(frozen=True)
class Lighting:
    """Light state for one frame. Positions in world metres, colours RGB in [0, 1]."""

    overhead_on: tuple[bool, bool] = (True, True)
    spot_on: tuple[bool, bool] = (True, True)
    spot_pos: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-3.0, -3.0, 2.5), (3.0, 3.0, 2.5))
    spot_color: tuple[RGB, RGB] = ((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    dark: bool = False  # a very dark spell: everything dimmed to a few percent
    dark_level: float = 0.04  # the share of the light left during a dark spell


@dataclass(frozen=True)
class Snapshot:
    """Everything the renderer needs for one frame. people[0] is the target (the nearest person)."""

    camera: CameraState
    people: tuple[tuple[PersonLook, PersonState], ...]
    lighting: Lighting = field(default_factory=Lighting)


def relative_pose(look: PersonLook, person: PersonState, camera: CameraState) -> np.ndarray:
    """Head pose label (x, y, z, theta) in the drone's yaw frame: x forward, y left, z up; theta the
    face's yaw in that frame less pi (0 when the face looks straight at the camera)."""
    d = head_centre(look, person) - np.array([camera.x, camera.y, camera.z])
    theta = float(wrap_angle(person.head_yaw - camera.yaw - math.pi))
    x, y = world_to_yaw(d[:2], camera.yaw)
    return np.array([x, y, d[2], theta])


def projected_radius_px(distance: float, width: int = IMAGE_SHAPE[1], hfov_deg: float = CAMERA_HFOV_DEG) -> float:
    """Apparent radius in pixels of the head at a given forward distance."""
    return focal_length_px(width, hfov_deg) * HEAD_RADIUS / max(distance, 1e-6)
