"""The room and the people as MuJoCo sees them: the MJCF text, where each body part goes for a
given look, procedural textures. No GL here; `follower.sim.render` compiles this once and drives it.

Conventions: world x, y on the floor, z up (follower.sim.state). Person body geoms are in the body
frame (origin on the floor under the head, x forward); head geoms in the head frame (origin at
`head_centre`, x the facing). Hidden parts are parked at HIDDEN_Z and put in HIDDEN_GROUP.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from follower.core.camera import vertical_fov_deg
from follower.sim.state import HEAD_RADIUS, PersonLook, PersonState, head_centre

_STANDING = PersonState(x=0.0, y=0.0, body_yaw=0.0, head_yaw=0.0, crouch=0.0)
ROOM_HALF = 5.0  # m: the room spans [-5, 5] x [-5, 5]
ROOM_HEIGHT = 3.0  # m
HIDDEN_Z = -50.0  # m: where unused bodies and hidden geoms go (below the opaque floor)
HIDDEN_GROUP = 5  # geom group the renderer never draws: hidden geoms cost nothing per frame

# Head ellipsoid semi-axes (front, side, up); their mean is about HEAD_RADIUS.
HEAD_SEMI = (0.100, 0.082, 0.118)
assert abs(sum(HEAD_SEMI) / 3 - HEAD_RADIUS) < 0.015

N_DESKS = 4
N_SHELVES = 2
N_WINDOWS = 3
N_POSTERS = 3
N_BOXES = 3
SHADOW_Z = 0.003  # m above the floor
SHADOW_ALPHA = 0.35
TEX_SIZE = 128
HEADWEAR = ("none", "cap", "headband", "beanie")
PATTERNS = ("solid", "hstripes", "vstripes", "checks", "dots", "heather")
HAIR_STYLES = ("short", "long", "bun", "ponytail", "curly", "buzz", "bald")
PATTERN_SIZE = 64  # px, each person slot's clothing textures (top, bottom)

# Person geoms: name -> MuJoCo geom type. Placement and size come from `person_layout`.
BODY_PARTS = {
    "torso": "ellipsoid",
    "chest": "ellipsoid",
    "shoulders": "capsule",
    "pelvis": "ellipsoid",
    "arm_l": "capsule",
    "arm_r": "capsule",
    "hand_l": "sphere",
    "hand_r": "sphere",
    "leg_l": "capsule",
    "leg_r": "capsule",
    "shoe_l": "box",
    "shoe_r": "box",
    "neck": "capsule",
    "scarf": "ellipsoid",
    "strap_l": "box",
    "strap_r": "box",
    "shadow": "cylinder",
}
# Garment geoms take their slot's patterned material (`p{p}_top`, `p{p}_bottom`); arms only in sleeves.
TOP_PARTS = ("torso", "shoulders", "arm_l", "arm_r")
BOTTOM_PARTS = ("pelvis", "leg_l", "leg_r")
HEAD_PARTS = {
    "head": "ellipsoid",
    "hair": "ellipsoid",
    "hair_long": "ellipsoid",
    "bun": "sphere",
    "ponytail": "capsule",
    "beard": "ellipsoid",
    "glasses": "box",
    "ear_l": "ellipsoid",
    "ear_r": "ellipsoid",
    "eye_l": "box",  # features of a pixel or two are boxes: 12 triangles instead of a few hundred
    "eye_r": "box",
    "brow_l": "box",
    "brow_r": "box",
    "nose": "box",
    "mouth": "box",
    "cap": "ellipsoid",
    "visor": "ellipsoid",
    "band": "ellipsoid",
    "beanie": "ellipsoid",
    "phones": "box",
    "cup_l": "ellipsoid",
    "cup_r": "ellipsoid",
}


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def quat_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def quat_head(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """The head's orientation: yaw about z, then pitch about the head's y (> 0 looks down), then roll
    about its x (> 0 tilts towards its right shoulder)."""
    qp = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    qr = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    return quat_mul(quat_mul(quat_yaw(yaw), qp), qr)


def quat_from_z(direction) -> np.ndarray:
    """Quaternion turning +z onto `direction` (capsules lie along their local z)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s = np.linalg.norm(axis)
    c = float(np.dot(z, d))
    if s < 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0]) if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    angle = math.atan2(s, c)
    axis = axis / s
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product (w, x, y, z): rotation b, then a."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def capsule(p0, p1, radius):
    """(pos, quat, size) of a capsule from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    half = max(np.linalg.norm(p1 - p0) / 2.0, 1e-4)
    return (p0 + p1) / 2.0, quat_from_z(p1 - p0), np.array([radius, half, 0.0])


def bar(p0, p1, half_thickness):
    """(pos, quat, size) of a box from p0 to p1, `half_thickness` across."""
    pos, quat, size = capsule(p0, p1, half_thickness)
    return pos, quat, np.array([half_thickness, half_thickness, size[1] + half_thickness])


def scene_xml(max_people: int, width: int, height: int) -> str:
    """The MJCF text of the room; sizes and colours here are placeholders that sessions overwrite."""
    fovy = vertical_fov_deg(width, height)
    textures = []
    for name in ("floor", "wall0", "wall1", "ceiling"):
        textures.append(
            f'<texture name="tex_{name}" type="2d" builtin="flat" width="{TEX_SIZE}" height="{TEX_SIZE}" rgb1="0.6 0.6 0.6"/>'
        )
    mats = [
        '<material name="floor" texture="tex_floor" texrepeat="4 4" texuniform="false" specular="0.15" shininess="0.2"/>',
        '<material name="wall0" texture="tex_wall0" texrepeat="3 1" texuniform="false" specular="0.05" shininess="0.1"/>',
        '<material name="wall1" texture="tex_wall1" texrepeat="3 1" texuniform="false" specular="0.05" shininess="0.1"/>',
        '<material name="ceiling" texture="tex_ceiling" texrepeat="5 5" texuniform="false" specular="0.0" shininess="0.0"/>',
        '<material name="matte" specular="0.05" shininess="0.1"/>',
        '<material name="skin" specular="0.15" shininess="0.3"/>',
        '<material name="glow" emission="1" specular="0"/>',
    ]
    body = _room_geoms(ROOM_HALF) + _furniture()
    people_textures, people_mats, people_bodies = _people(max_people)
    textures += people_textures
    mats += people_mats
    body += people_bodies
    # The drone's front camera: local -z looks along the body's +x, local +y is up (level, no roll).
    body.append(
        f'<body name="drone" mocap="true" pos="0 0 1.5">'
        f'<camera name="front" pos="0 0 0" xyaxes="0 -1 0 0 0 1" fovy="{fovy:.9g}"/></body>'
    )
    # Two overhead lamps pointing down; two movable spots. Wide cutoffs make spots behave as lamps.
    lights = [
        '<light name="overhead0" type="spot" pos="-2 0 2.95" dir="0 0 -1" cutoff="85" exponent="2" castshadow="false" diffuse="0.5 0.5 0.5" ambient="0.1 0.1 0.1" specular="0.1 0.1 0.1"/>',
        '<light name="overhead1" type="spot" pos="2 0 2.95" dir="0 0 -1" cutoff="85" exponent="2" castshadow="false" diffuse="0.5 0.5 0.5" ambient="0.1 0.1 0.1" specular="0.1 0.1 0.1"/>',
        '<light name="spot0" type="spot" pos="-3 -3 2.5" dir="1 1 -0.5" cutoff="70" exponent="3" castshadow="false" diffuse="0.4 0.4 0.4" ambient="0.03 0.03 0.03" specular="0.1 0.1 0.1"/>',
        '<light name="spot1" type="spot" pos="3 3 2.5" dir="-1 -1 -0.5" cutoff="70" exponent="3" castshadow="false" diffuse="0.4 0.4 0.4" ambient="0.03 0.03 0.03" specular="0.1 0.1 0.1"/>',
    ]
    return f"""<mujoco model="follower_room">
  <statistic extent="10" center="0 0 1.5"/>
  <visual>
    <global offwidth="{width}" offheight="{height}" fovy="{fovy:.9g}"/>
    <!-- Coarser than 16/8/4 slices/stacks/quads: the frame is vertex-bound, and at 108x60 no facet shows. -->
    <quality shadowsize="0" numslices="12" numstacks="6" numquads="1" offsamples="0"/>
    <headlight active="1" ambient="0.3 0.3 0.3" diffuse="0 0 0" specular="0 0 0"/>
    <map znear="0.004" zfar="3"/>
  </visual>
  <asset>{"".join(textures)}{"".join(mats)}</asset>
  <worldbody>{"".join(lights)}{"".join(body)}</worldbody>
</mujoco>"""




def _room_geoms(h: float) -> list[str]:
    """Floor, ceiling, walls and baseboards of a room of half-width h."""
    body = []
    # Floor, ceiling and walls as planes (box faces light wrongly with per-vertex lighting).
    body.append(f'<geom name="floor" type="plane" size="{h} {h} 0.5" material="floor"/>')
    body.append(
        f'<geom name="ceiling" type="plane" pos="0 0 {ROOM_HEIGHT}" size="{h} {h} 0.5" xyaxes="1 0 0 0 -1 0" material="ceiling"/>'
    )
    for i, (nx, ny) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        pos = (-nx * h, -ny * h, ROOM_HEIGHT / 2)  # wall at -n*h, facing n (inwards)
        xaxis = (-ny, nx, 0)  # up x n
        mat = "wall0" if i < 2 else "wall1"
        body.append(
            f'<geom name="wall{i}" type="plane" pos="{_fmt(pos)}" size="{h} {ROOM_HEIGHT / 2} 0.5" '
            f'xyaxes="{_fmt(xaxis)} 0 0 1" material="{mat}"/>'
        )
    # Baseboards: thin dark strips low on each wall.
    for i, (nx, ny) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        pos = (-nx * (h - 0.01), -ny * (h - 0.01), 0.05)
        xaxis = (-ny, nx, 0)
        body.append(
            f'<geom name="base{i}" type="plane" pos="{_fmt(pos)}" size="{h} 0.05 0.5" xyaxes="{_fmt(xaxis)} 0 0 1" '
            f'material="matte" rgba="0.25 0.22 0.2 1"/>'
        )
    return body


def _furniture() -> list[str]:
    """The mocap bodies that sessions place (or hide): wall things, lamps, a door, desks, shelves, boxes, a plant."""
    body = []
    # Wall-mounted things (windows, posters, a door): mocap bodies whose local +z faces into the room.
    for i in range(N_WINDOWS):
        body.append(
            f'<body name="window{i}" mocap="true" pos="0 0 {HIDDEN_Z}">'
            f'<geom name="window{i}_frame" type="plane" size="0.6 0.6 0.5" pos="0 0 0.005" material="matte" rgba="0.9 0.9 0.9 1"/>'
            f'<geom name="window{i}_glass" type="plane" size="0.55 0.55 0.5" pos="0 0 0.01" material="glow" rgba="0.85 0.9 1 1"/>'
            f'<geom name="window{i}_bar" type="plane" size="0.02 0.55 0.5" pos="0 0 0.015" material="matte" rgba="0.9 0.9 0.9 1"/>'
            "</body>"
        )
    for i in range(N_POSTERS):
        body.append(
            f'<body name="poster{i}" mocap="true" pos="0 0 {HIDDEN_Z}">'
            f'<geom name="poster{i}_bg" type="plane" size="0.4 0.3 0.5" pos="0 0 0.005" material="matte" rgba="0.9 0.9 0.9 1"/>'
            f'<geom name="poster{i}_fig" type="plane" size="0.2 0.15 0.5" pos="0 0 0.01" material="matte" rgba="0.3 0.3 0.6 1"/>'
            "</body>"
        )
    # Ceiling lamps: glowing panels where the overhead lights hang (the light itself is invisible).
    for i in range(2):
        body.append(
            f'<body name="lamp{i}" mocap="true" pos="0 0 {HIDDEN_Z}">'
            f'<geom name="lamp{i}_panel" type="plane" size="0.6 0.3 0.5" pos="0 0 -0.012" xyaxes="1 0 0 0 -1 0" material="glow" rgba="1 1 0.95 1"/>'
            f'<geom name="lamp{i}_rim" type="plane" size="0.64 0.34 0.5" pos="0 0 -0.006" xyaxes="1 0 0 0 -1 0" material="matte" rgba="0.6 0.6 0.6 1"/>'
            "</body>"
        )
    body.append(
        f'<body name="door" mocap="true" pos="0 0 {HIDDEN_Z}">'
        f'<geom name="door_leaf" type="plane" size="0.45 1.0 0.5" pos="0 0 0.005" material="matte" rgba="0.5 0.35 0.2 1"/>'
        f'<geom name="door_knob" type="sphere" size="0.035" pos="0.35 -0.05 0.04" material="matte" rgba="0.8 0.8 0.75 1"/>'
        "</body>"
    )
    # Desks with a monitor, a chair; shelves; a plant. Local +x faces into the room.
    for i in range(N_DESKS):
        body.append(
            f'<body name="desk{i}" mocap="true" pos="0 0 {HIDDEN_Z}">'
            f'<geom name="desk{i}_top" type="box" size="0.4 0.7 0.02" pos="0 0 0.74" material="matte" rgba="0.7 0.6 0.45 1"/>'
            f'<geom name="desk{i}_leg_l" type="box" size="0.38 0.02 0.36" pos="0 0.66 0.36" material="matte" rgba="0.3 0.3 0.3 1"/>'
            f'<geom name="desk{i}_leg_r" type="box" size="0.38 0.02 0.36" pos="0 -0.66 0.36" material="matte" rgba="0.3 0.3 0.3 1"/>'
            f'<geom name="desk{i}_mon" type="box" size="0.02 0.3 0.19" pos="-0.2 0 1.1" material="matte" rgba="0.08 0.08 0.08 1"/>'
            f'<geom name="desk{i}_stand" type="box" size="0.02 0.03 0.12" pos="-0.22 0 0.86" material="matte" rgba="0.1 0.1 0.1 1"/>'
            f'<geom name="desk{i}_screen" type="box" size="0.003 0.28 0.17" pos="-0.178 0 1.1" material="glow" rgba="0.3 0.45 0.7 1"/>'
            f'<geom name="desk{i}_seat" type="box" size="0.23 0.23 0.04" pos="0.55 0 0.46" material="matte" rgba="0.15 0.15 0.2 1"/>'
            f'<geom name="desk{i}_back" type="box" size="0.03 0.22 0.25" pos="0.78 0 0.78" material="matte" rgba="0.15 0.15 0.2 1"/>'
            f'<geom name="desk{i}_post" type="capsule" size="0.025 0.2" pos="0.55 0 0.22" material="matte" rgba="0.2 0.2 0.2 1"/>'
            "</body>"
        )
    for i in range(N_SHELVES):
        books = "".join(
            f'<geom name="shelf{i}_books{k}" type="box" size="0.12 0.35 0.12" pos="0.05 0 {0.42 + 0.5 * k}" material="matte" rgba="0.6 0.2 0.2 1"/>'
            for k in range(3)
        )
        body.append(
            f'<body name="shelf{i}" mocap="true" pos="0 0 {HIDDEN_Z}">'
            f'<geom name="shelf{i}_case" type="box" size="0.18 0.45 0.9" pos="-0.02 0 0.9" material="matte" rgba="0.55 0.45 0.35 1"/>'
            f"{books}</body>"
        )
    for i in range(N_BOXES):
        body.append(
            f'<body name="box{i}" mocap="true" pos="0 0 {HIDDEN_Z}">'
            f'<geom name="box{i}_box" type="box" size="0.2 0.3 0.2" pos="0 0 0.2" material="matte" rgba="0.6 0.45 0.3 1"/></body>'
        )
    body.append(
        f'<body name="plant" mocap="true" pos="0 0 {HIDDEN_Z}">'
        '<geom name="plant_pot" type="cylinder" size="0.18 0.2" pos="0 0 0.2" material="matte" rgba="0.6 0.35 0.25 1"/>'
        '<geom name="plant_leaves" type="ellipsoid" size="0.35 0.35 0.5" pos="0 0 0.85" material="matte" rgba="0.2 0.45 0.2 1"/>'
        "</body>"
    )
    return body


def _people(max_people: int) -> tuple[list[str], list[str], list[str]]:
    """(textures, materials, bodies) of the pool of people, each a body and a head of mocap geoms."""
    textures, mats, body = [], [], []
    for p in range(max_people):
        for part in ("top", "bottom"):
            textures.append(
                f'<texture name="tex_p{p}_{part}" type="2d" builtin="flat" width="{PATTERN_SIZE}" height="{PATTERN_SIZE}" rgb1="0.6 0.6 0.6"/>'
            )
            mats.append(f'<material name="p{p}_{part}" texture="tex_p{p}_{part}" specular="0.05" shininess="0.1"/>')

        def body_material(n: str) -> str:
            if n in TOP_PARTS:
                return f"p{p}_top"
            if n in BOTTOM_PARTS:
                return f"p{p}_bottom"
            return "skin" if n in ("hand_l", "hand_r", "neck") else "matte"

        parts = "".join(
            f'<geom name="p{p}_{n}" type="{t}" size="0.05 0.05 0.05" material="{body_material(n)}"/>'
            for n, t in BODY_PARTS.items()
        )
        head = "".join(
            f'<geom name="p{p}_{n}" type="{t}" size="0.05 0.05 0.05" material="{"skin" if n in ("head", "ear_l", "ear_r", "nose") else "matte"}"/>'
            for n, t in HEAD_PARTS.items()
        )
        body.append(f'<body name="p{p}_body" mocap="true" pos="0 0 {HIDDEN_Z}">{parts}</body>')
        body.append(f'<body name="p{p}_head" mocap="true" pos="0 0 {HIDDEN_Z}">{head}</body>')
    return textures, mats, body


def person_layout(look: PersonLook, style: dict) -> tuple[dict, dict]:
    """Placement (pos, quat, size) of every body and head geom for a standing person of `look`.

    Body geoms are in the body frame (origin on the floor under the head, x forward); head geoms are
    in the head frame (origin at the head's centre). `style` holds what the renderer draws per person
    and session (`draw_style`): head size and shape, build, hair, accessories.
    """
    if look.headwear not in HEADWEAR:
        raise ValueError(f"headwear must be one of {HEADWEAR}, got {look.headwear!r}")
    return _body_layout(look, style), _head_layout(look, style)


def _body_layout(look: PersonLook, style: dict) -> dict:
    """The body geoms of person_layout, in the body frame."""
    H = look.height
    half_w = look.width / 2.0
    depth = style["depth"]
    hc = float(head_centre(look, _STANDING)[2])
    c = style.get("head", HEAD_SEMI)[2]  # the head's vertical semi-axis: where the neck ends
    shoulder_z = style.get("shoulder", 0.818) * H
    hip_z = style.get("hip", 0.52) * H
    arm_r = 0.042 * style["girth"]
    leg_r = 0.07 * style["girth"]
    unit = np.array([1.0, 0.0, 0.0, 0.0])
    hidden = ((0, 0, HIDDEN_Z), unit, (0.01, 0.01, 0.01))
    body = {}
    torso_top = shoulder_z - 0.02
    torso_bot = hip_z + 0.05
    torso_half = (torso_top - torso_bot) / 2 + 0.05
    torso_z = (torso_top + torso_bot) / 2
    body["torso"] = ((0, 0, torso_z), unit, (depth, half_w - 0.03, torso_half))
    if style["jacket"] is not None:  # the shirt shows between the open jacket's fronts
        body["chest"] = ((0.6 * depth, 0, torso_z + 0.03), unit, (0.45 * depth, 0.3 * (half_w - 0.03), 0.85 * torso_half))
    else:
        body["chest"] = hidden
    body["shoulders"] = capsule((0, half_w - 0.06, shoulder_z - 0.05), (0, -(half_w - 0.06), shoulder_z - 0.05), 0.06 * style["girth"])
    body["pelvis"] = ((0, 0, hip_z + 0.03), unit, (depth * 0.9, half_w * 0.78, 0.1))
    hand_z = 0.39 * H
    spread = style["arm_spread"]
    for side, sgn in (("l", 1), ("r", -1)):
        top = (0.0, sgn * (half_w - 0.04), shoulder_z - 0.06)
        hand = (0.03, sgn * (half_w - 0.02 + spread), hand_z + arm_r)
        body[f"arm_{side}"] = capsule(top, hand, arm_r)
        body[f"hand_{side}"] = ((hand[0], hand[1], hand_z), unit, (0.045, 0, 0))
        foot_y = sgn * 0.1 * style["girth"]
        body[f"leg_{side}"] = capsule((0, foot_y, hip_z), (0, foot_y, 0.08), leg_r)
        body[f"shoe_{side}"] = ((0.05, foot_y, 0.04), unit, (0.13, 0.055, 0.045))
        # Backpack straps: two bands over the chest, from the shoulders down to the waist.
        if style.get("straps") is not None:
            sy = sgn * 0.5 * (half_w - 0.03)
            body[f"strap_{side}"] = ((depth * 0.98, sy, torso_z + 0.04), unit, (0.012, 0.022, torso_half * 0.8))
        else:
            body[f"strap_{side}"] = hidden
    neck_bot = shoulder_z - 0.04
    neck_top = hc - 0.7 * c
    body["neck"] = capsule((0, 0, neck_bot), (-0.01, 0, neck_top), 0.05)
    body["scarf"] = (((0.01, 0, neck_bot + 0.02), unit, (0.085, 0.1, 0.05)) if style.get("scarf") is not None
                     else hidden)
    # A soft dark patch on the floor stands in for the shadow (shadow maps cost 5-20x); render()
    # keeps it on the floor when the body drops in a crouch.
    body["shadow"] = ((0.02, 0, SHADOW_Z), unit, (half_w + 0.08, 0.001, 0))
    return body


def _head_layout(look: PersonLook, style: dict) -> dict:
    """The head geoms of person_layout, in the head frame."""
    a, b, c = style.get("head", HEAD_SEMI)
    unit = np.array([1.0, 0.0, 0.0, 0.0])
    hidden = ((0, 0, HIDDEN_Z), unit, (0.01, 0.01, 0.01))
    head = {}
    head["head"] = ((0, 0, 0), unit, (a, b, c))
    # Hair covers the back and the top; the face is the front part of the head left uncovered.
    hair = style["hair"]
    hair_front = style["hair_front"]
    hx = (a + hair_front) / 2.0 + 0.01
    if hair == "bald":
        head["hair"] = hidden
    elif hair == "buzz":  # a thin layer close to the scalp
        head["hair"] = ((-(hx - hair_front) - 0.01, 0, 0.02), unit, (hx, b + 0.002, c + 0.002))
    elif hair == "curly":  # volume all round
        head["hair"] = ((-(hx - hair_front) + 0.005, 0, 0.03), unit, (hx + 0.02, b + 0.03, c + 0.03))
    else:
        head["hair"] = ((-(hx - hair_front), 0, 0.018), unit, (hx, b + 0.008, c + 0.008))
    head["hair_long"] = ((-0.05, 0, -0.1), unit, (0.07, b + 0.01, 0.16)) if hair == "long" else hidden
    head["bun"] = ((-0.1, 0, 0.06), unit, (0.045, 0, 0)) if hair == "bun" else hidden
    head["ponytail"] = capsule((-a - 0.01, 0, 0.02), (-a - 0.05, 0, -0.14), 0.03) if hair == "ponytail" else hidden
    # A beard wraps the chin and jaw (it must stand out of the head's surface there).
    head["beard"] = ((0.42 * a, 0, -0.61 * c), unit, (0.52 * a, b - 0.012, 0.42 * c)) if style["beard"] else hidden
    head["ear_l"] = ((-0.005, b - 0.005, 0.0), unit, (0.02, 0.012, 0.032))
    head["ear_r"] = ((-0.005, -(b - 0.005), 0.0), unit, (0.02, 0.012, 0.032))

    def on_surface(y, z):  # x of the ellipsoid's front surface at (y, z)
        return a * math.sqrt(max(1.0 - (y / b) ** 2 - (z / c) ** 2, 0.0))

    eye_y, eye_z = 0.39 * b, 0.19 * c
    ex = on_surface(eye_y, eye_z) - 0.006
    head["eye_l"] = ((ex + 0.002, eye_y, eye_z), unit, (0.011, 0.012, 0.01))
    head["eye_r"] = ((ex + 0.002, -eye_y, eye_z), unit, (0.011, 0.012, 0.01))
    bx = on_surface(eye_y, eye_z + 0.025) - 0.002
    head["brow_l"] = bar((bx, eye_y + 0.015, eye_z + 0.026), (bx, eye_y - 0.017, eye_z + 0.03), 0.006)
    head["brow_r"] = bar((bx, -(eye_y + 0.015), eye_z + 0.026), (bx, -(eye_y - 0.017), eye_z + 0.03), 0.006)
    nx = on_surface(0.0, -0.01)
    head["nose"] = ((nx + 0.002, 0, -0.01), quat_from_z((0.3, 0, 1)), (0.014, 0.016, 0.03))
    mz = -0.49 * c
    mx = on_surface(0.0, mz) - 0.004
    head["mouth"] = bar((mx, 0.022, mz), (mx, -0.022, mz), 0.008)
    glasses = style["glasses"]
    if glasses:
        gx = ex + 0.014
        half = 0.014 if glasses == "sun" else 0.007  # sunglasses: a wide dark band
        head["glasses"] = bar((gx - 0.004, eye_y + 0.03, eye_z + 0.004), (gx - 0.004, -(eye_y + 0.03), eye_z + 0.004), half)
    else:
        head["glasses"] = hidden
    # Headwear encloses the hair's top (up to hair centre + semi-axis, about c + 0.03 above the centre).
    hair_top = _hair_top(style)
    if look.headwear == "cap":
        head["cap"] = ((-0.008, 0, 0.51 * c), unit, (a + 0.012, b + 0.014, hair_top + 0.008 - 0.51 * c))
        # The visor dips towards its front edge, so that from the front its dark top shows.
        head["visor"] = ((a + 0.035, 0, 0.41 * c), quat_from_z((0.3, 0, 1)), (0.06, 0.072, 0.008))
    else:
        head["cap"] = hidden
        head["visor"] = hidden
    head["band"] = ((-0.012, 0, 0.42 * c), unit, (a + 0.02, b + 0.018, 0.016)) if look.headwear == "headband" else hidden
    # A knitted hat: covers the forehead to the brows and the ears' tops.
    head["beanie"] = (((-0.012, 0, 0.55 * c), unit, (a + 0.016, b + 0.018, hair_top + 0.012 - 0.55 * c))
                      if look.headwear == "beanie" else hidden)
    if style.get("headphones") is not None:
        head["phones"] = ((-0.01, 0, hair_top + 0.004), unit, (0.012, b + 0.012, 0.006))
        head["cup_l"] = ((-0.005, b + 0.012, 0.0), unit, (0.035, 0.018, 0.042))
        head["cup_r"] = ((-0.005, -(b + 0.012), 0.0), unit, (0.035, 0.018, 0.042))
    else:
        head["phones"] = head["cup_l"] = head["cup_r"] = hidden
    return head


def _hair_top(style: dict) -> float:
    """Height of the hair's top above the head's centre, m."""
    c = style.get("head", HEAD_SEMI)[2]
    return c + {"curly": 0.06, "buzz": 0.022, "bald": 0.0}.get(style["hair"], 0.026)


def head_top(style: dict, headwear: str) -> float:
    """Height of the silhouette's top (hair, headwear, headphones) above the head's centre, m."""
    top = _hair_top(style) + {"cap": 0.008, "beanie": 0.012}.get(headwear, 0.0)
    return top + (0.01 if style.get("headphones") is not None and headwear not in ("cap", "beanie") else 0.0)


def draw_style(rng: np.random.Generator, jackets) -> dict:
    """What a person looks like beyond their `PersonLook`, drawn per person slot and session: head size
    and shape, build, hair style, accessories, clothing patterns. Continuous where people are."""
    s = float(rng.uniform(0.9, 1.1))  # head size
    head = tuple(float(v * s * rng.uniform(0.94, 1.06)) for v in HEAD_SEMI)
    glasses = rng.random()
    return {
        "head": head,
        "shoulder": float(rng.uniform(0.80, 0.835)),  # shoulder and hip heights, fractions of the height
        "hip": float(rng.uniform(0.495, 0.545)),
        "depth": float(rng.uniform(0.09, 0.16)),
        "girth": float(rng.uniform(0.85, 1.25)),
        "arm_spread": float(rng.uniform(0.0, 0.12)),
        "hair_front": float(rng.uniform(-0.03, 0.05)),  # > 0: a fringe over the forehead
        "hair": str(rng.choice(HAIR_STYLES, p=[0.36, 0.2, 0.08, 0.1, 0.12, 0.09, 0.05])),
        "beard": bool(rng.random() < 0.15),
        "glasses": "sun" if glasses < 0.05 else "clear" if glasses < 0.27 else "",
        "sleeves": bool(rng.random() < 0.7),
        "jacket": rgb_jitter(rng, jackets[int(rng.integers(len(jackets)))], 0.04) if rng.random() < 0.3 else None,
        "shoes": tuple(float(v) for v in rng.uniform(0.05, 0.35, 3)),
        "scarf": tuple(float(v) for v in rng.uniform(0.05, 0.9, 3)) if rng.random() < 0.1 else None,
        "straps": tuple(float(v) for v in rng.uniform(0.03, 0.5, 3)) if rng.random() < 0.18 else None,
        "headphones": tuple(float(v) for v in rng.uniform(0.03, 0.4, 3)) if rng.random() < 0.07 else None,
        "top_pattern": pattern_params(rng, top=True),
        "bottom_pattern": pattern_params(rng, top=False),
    }


def pattern_params(rng: np.random.Generator, top: bool) -> dict:
    """A garment's pattern: its kind, scale, phase, and the accent colour's offset from the garment's."""
    p = (0.42, 0.14, 0.1, 0.12, 0.07, 0.15) if top else (0.6, 0.03, 0.06, 0.06, 0.0, 0.25)
    kind = str(rng.choice(PATTERNS, p=p))
    return {
        "kind": kind,
        "period": int(rng.integers(4, 17)),  # px of the 64 px texture
        "phase": int(rng.integers(0, 16)),
        "duty": float(rng.uniform(0.25, 0.6)),
        # Accent: mostly a lighter or darker shade, sometimes a contrasting colour.
        "accent": tuple(float(v) for v in rng.uniform(0.05, 0.95, 3)) if rng.random() < 0.4 else float(rng.choice([0.45, 1.7])),
        "seed": int(rng.integers(2**31)),
    }


def pattern_texture(base, params: dict, size: int = PATTERN_SIZE) -> np.ndarray:
    """RGB uint8 (size, size, 3) of a garment of colour `base` with pattern `params` (pure)."""
    base = np.asarray(base, dtype=np.float32)[:3]
    acc = params["accent"]
    accent = np.clip(base * acc, 0, 1) if isinstance(acc, float) else np.asarray(acc, dtype=np.float32)
    if isinstance(acc, float) and acc > 1:
        accent = np.clip(base + (1 - base) * 0.5, 0, 1)  # a lighter shade even of a dark colour
    n, per, ph, duty = size, params["period"], params["phase"], params["duty"]
    i = (np.arange(n) + ph) % per < duty * per
    kind = params["kind"]
    if kind == "solid":
        mask = np.zeros((n, n), bool)
    elif kind == "hstripes":
        mask = np.repeat(i[:, None], n, 1)
    elif kind == "vstripes":
        mask = np.repeat(i[None, :], n, 0)
    elif kind == "checks":
        mask = i[:, None] ^ i[None, :]
    elif kind == "dots":
        yy, xx = np.mgrid[0:n, 0:n]
        mask = ((yy + ph) % per - per / 2) ** 2 + ((xx + ph) % per - per / 2) ** 2 < (duty * per / 2) ** 2
    else:  # heather: fine two-tone noise (knits, denim)
        mask = np.random.default_rng(params["seed"]).random((n, n)) < duty * 0.6
    img = np.where(mask[..., None], accent, base)
    return _to_u8(img)


def rgba(rgb, alpha: float = 1.0) -> np.ndarray:
    out = np.clip(np.asarray(rgb, dtype=float)[:3], 0.0, 1.0)
    # MuJoCo substitutes the material's colour for geoms whose rgba is exactly the default grey.
    if np.allclose(out, 0.5):
        out = out + 1e-3
    return np.array([out[0], out[1], out[2], alpha])


def shade(rgb, factor: float):
    return tuple(float(np.clip(c * factor, 0.0, 1.0)) for c in rgb)


# Wall items are planes (normal = local z): turn local z onto the body's +x (into the room), local y up.
WALL_ITEM_QUAT = np.array([0.5, 0.5, 0.5, 0.5])


def wall_frame(wall: int, along: float, off: float):
    """Position `off` metres out from wall `wall` at `along` metres along it, and a yaw facing inwards."""
    h = ROOM_HALF
    if wall == 0:  # x = -h, facing +x
        pos, yaw = (-h + off, along), 0.0
    elif wall == 1:  # x = +h, facing -x
        pos, yaw = (h - off, along), math.pi
    elif wall == 2:  # y = -h, facing +y
        pos, yaw = (along, -h + off), math.pi / 2
    else:  # y = +h, facing -y
        pos, yaw = (along, h - off), -math.pi / 2
    return np.array(pos), quat_yaw(yaw)


def rgb_jitter(rng, rgb, amount):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in rgb)


def _noise(rng, size, scale):
    """Smooth-ish noise: coarse random grid upsampled, plus fine grain."""
    coarse = rng.normal(0, 1, (size // 16, size // 16)).astype(np.float32)
    smooth = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    return scale * smooth + 0.3 * scale * rng.normal(0, 1, (size, size)).astype(np.float32)


def _to_u8(img) -> np.ndarray:
    return np.clip(np.asarray(img) * 255.0, 0, 255).astype(np.uint8)


def floor_texture(rng, kind: str) -> np.ndarray:
    n = TEX_SIZE
    if kind == "planks":
        base = np.array(rng.choice([(0.55, 0.4, 0.25), (0.7, 0.55, 0.38), (0.4, 0.28, 0.18), (0.75, 0.7, 0.6)]))
        img = np.tile(base, (n, n, 1)).astype(np.float32)
        rows = n // 8
        for r in range(8):
            img[r * rows:(r + 1) * rows] *= float(rng.uniform(0.85, 1.1))
            img[r * rows] *= 0.6
            cut = int(rng.integers(0, n))
            img[r * rows:(r + 1) * rows, cut] *= 0.6
        grain = cv2.resize(rng.normal(0, 0.05, (n, 8)).astype(np.float32), (n, n), interpolation=cv2.INTER_LINEAR)
        img *= (1.0 + grain)[..., None]
    elif kind == "tiles":
        grey = rng.uniform(0.4, 0.72)
        tint = rng.uniform(0.35, 0.7, 3) if rng.random() < 0.5 else np.full(3, grey)
        base = 0.6 * grey + 0.4 * tint  # tiles are greys and muted colours
        img = np.tile(base, (n, n, 1)).astype(np.float32)
        step = n // 4
        img[::step] *= 0.65
        img[:, ::step] *= 0.65
        img *= (1.0 + _noise(rng, n, 0.03))[..., None]
    else:
        carpets = [(0.35, 0.35, 0.38), (0.25, 0.3, 0.4), (0.4, 0.33, 0.25), (0.5, 0.45, 0.38), (0.28, 0.33, 0.28),
                   (0.42, 0.22, 0.2), (0.2, 0.2, 0.22)]
        base = np.array(rgb_jitter(rng, carpets[int(rng.integers(len(carpets)))], 0.04))
        img = np.tile(base, (n, n, 1)).astype(np.float32)
        img *= (1.0 + _noise(rng, n, 0.08))[..., None]
    return _to_u8(img)


def wall_texture(rng) -> np.ndarray:
    n = TEX_SIZE
    palette = [(0.85, 0.83, 0.78), (0.75, 0.8, 0.82), (0.9, 0.88, 0.8), (0.7, 0.72, 0.68), (0.8, 0.7, 0.6), (0.55, 0.62, 0.7), (0.6, 0.68, 0.55)]
    base = np.array(rgb_jitter(rng, palette[int(rng.integers(len(palette)))], 0.05))
    img = np.tile(base, (n, n, 1)).astype(np.float32)
    img *= (1.0 + _noise(rng, n, 0.025))[..., None]
    if rng.random() < 0.35:  # a two-tone wall: darker lower part
        low = np.array(rgb_jitter(rng, base * 0.75, 0.05))
        img[int(n * 0.62):] = low * (1.0 + _noise(rng, n, 0.02)[int(n * 0.62):, :, None])
    return _to_u8(img)


def ceiling_texture(rng) -> np.ndarray:
    n = TEX_SIZE
    img = np.full((n, n, 3), float(rng.uniform(0.8, 0.95)), dtype=np.float32)
    img *= (1.0 + _noise(rng, n, 0.02))[..., None]
    step = n // 2
    img[::step] *= 0.8
    img[:, ::step] *= 0.8
    return _to_u8(img)
