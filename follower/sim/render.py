"""The MuJoCo scene and its headless renderer: a 10 x 10 m room, a pool of people, four lights.

One MJCF model is compiled once per `Renderer`; everything that varies afterwards (appearance per
session, poses and lights per frame) is written into the model's arrays, because a recompile costs
about 25 ms and would change the number of bodies (shared/notes/MEASURED.md, "MuJoCo 4 as a headless
renderer"). The classic OpenGL renderer runs on Mesa llvmpipe through EGL; the settings that make it
fast (no shadows, coarse tessellation, no MSAA, planes for large surfaces, spot lights) are fixed here.

Each person is two mocap bodies: the body (torso, arms, legs, neck; yaw = body_yaw) and the head
(centred exactly at `state.head_centre`, yaw = head_yaw), so `state.project` of the relative head
position is where the head lands in the image.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must precede the mujoco import

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from follower.core.types import IMAGE_SHAPE  # noqa: E402
from follower.sim.state import (  # noqa: E402
    CROUCH_DROP,
    HEAD_RADIUS,
    PersonLook,
    PersonState,
    Snapshot,
    head_centre,
    vertical_fov_deg,
)
from follower.video.preprocess import preprocess  # noqa: E402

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
DARK_FACTOR = 0.04  # light left during a dark spell
SCREEN_DARK_FACTOR = 0.25  # screens keep glowing a little in the dark

# Person geoms: name -> (type, material). Placement comes from `_person_layout`.
_BODY_PARTS = {
    "torso": "ellipsoid",
    "shoulders": "capsule",
    "pelvis": "ellipsoid",
    "arm_l": "capsule",
    "arm_r": "capsule",
    "hand_l": "sphere",
    "hand_r": "sphere",
    "leg_l": "capsule",
    "leg_r": "capsule",
    "shoe_l": "ellipsoid",
    "shoe_r": "ellipsoid",
    "neck": "capsule",
    "shadow": "cylinder",
}
_HEAD_PARTS = {
    "head": "ellipsoid",
    "hair": "ellipsoid",
    "hair_long": "ellipsoid",
    "bun": "sphere",
    "beard": "ellipsoid",
    "glasses": "capsule",
    "ear_l": "ellipsoid",
    "ear_r": "ellipsoid",
    "eye_l": "sphere",
    "eye_r": "sphere",
    "brow_l": "capsule",
    "brow_r": "capsule",
    "nose": "ellipsoid",
    "mouth": "capsule",
    "cap": "ellipsoid",
    "visor": "ellipsoid",
    "band": "ellipsoid",
}


def _gl_context_class():
    """The GL context for MUJOCO_GL, even when mujoco was imported before this module set it
    (mujoco picks its `GLContext` at import time, and the glfw default fails headless)."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            GLContext = mujoco.GLContext
    except ImportError as err:
        raise RuntimeError(
            f"cannot open a headless OpenGL context (MUJOCO_GL={backend}): {err}; "
            "install the Debian packages with `bash scripts/system-deps.sh`"
        ) from err
    return GLContext


def _release_current(gl) -> None:
    """Unbind `gl` from this thread (EGL only; other backends rebind freely)."""
    if type(gl).__module__.startswith("mujoco.egl"):
        import mujoco.egl as egl

        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_CONTEXT)


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _quat_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])


def _quat_from_z(direction) -> np.ndarray:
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


def _quat_mul(a, b) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def _capsule(p0, p1, radius):
    """(pos, quat, size) of a capsule from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    half = max(np.linalg.norm(p1 - p0) / 2.0, 1e-4)
    return (p0 + p1) / 2.0, _quat_from_z(p1 - p0), np.array([radius, half, 0.0])


def _scene_xml(max_people: int, width: int, height: int) -> str:
    """The MJCF text of the room; sizes and colours here are placeholders that sessions overwrite."""
    h = ROOM_HALF
    fovy = vertical_fov_deg(width, height)
    mats = []
    textures = []
    for name in ("floor", "wall0", "wall1", "ceiling"):
        textures.append(
            f'<texture name="tex_{name}" type="2d" builtin="flat" width="{TEX_SIZE}" height="{TEX_SIZE}" rgb1="0.6 0.6 0.6"/>'
        )
    mats += [
        '<material name="floor" texture="tex_floor" texrepeat="4 4" texuniform="false" specular="0.15" shininess="0.2"/>',
        '<material name="wall0" texture="tex_wall0" texrepeat="3 1" texuniform="false" specular="0.05" shininess="0.1"/>',
        '<material name="wall1" texture="tex_wall1" texrepeat="3 1" texuniform="false" specular="0.05" shininess="0.1"/>',
        '<material name="ceiling" texture="tex_ceiling" texrepeat="5 5" texuniform="false" specular="0.0" shininess="0.0"/>',
        '<material name="matte" specular="0.05" shininess="0.1"/>',
        '<material name="skin" specular="0.15" shininess="0.3"/>',
        '<material name="glow" emission="1" specular="0"/>',
    ]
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
    # The pool of people.
    for p in range(max_people):
        parts = "".join(
            f'<geom name="p{p}_{n}" type="{t}" size="0.05 0.05 0.05" material="{"matte" if n not in ("hand_l", "hand_r", "neck") else "skin"}"/>'
            for n, t in _BODY_PARTS.items()
        )
        head = "".join(
            f'<geom name="p{p}_{n}" type="{t}" size="0.05 0.05 0.05" material="{"skin" if n in ("head", "ear_l", "ear_r", "nose") else "matte"}"/>'
            for n, t in _HEAD_PARTS.items()
        )
        body.append(f'<body name="p{p}_body" mocap="true" pos="0 0 {HIDDEN_Z}">{parts}</body>')
        body.append(f'<body name="p{p}_head" mocap="true" pos="0 0 {HIDDEN_Z}">{head}</body>')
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
    <quality shadowsize="0" numslices="16" numstacks="8" numquads="4" offsamples="0"/>
    <headlight active="1" ambient="0.3 0.3 0.3" diffuse="0 0 0" specular="0 0 0"/>
    <map znear="0.004" zfar="3"/>
  </visual>
  <asset>{"".join(textures)}{"".join(mats)}</asset>
  <worldbody>{"".join(lights)}{"".join(body)}</worldbody>
</mujoco>"""


def _person_layout(look: PersonLook, style: dict) -> tuple[dict, dict]:
    """Placement (pos, quat, size) of every body and head geom for a standing person of `look`.

    Body geoms are in the body frame (origin on the floor under the head, x forward); head geoms are
    in the head frame (origin at the head's centre).
    """
    H = look.height
    half_w = look.width / 2.0
    depth = style["depth"]
    hc = float(head_centre(look, _STANDING)[2])
    shoulder_z = 0.818 * H
    hip_z = 0.52 * H
    arm_r = 0.042 * style["girth"]
    leg_r = 0.07 * style["girth"]
    unit = np.array([1.0, 0.0, 0.0, 0.0])
    body = {}
    torso_top = shoulder_z - 0.02
    torso_bot = hip_z + 0.05
    body["torso"] = ((0, 0, (torso_top + torso_bot) / 2), unit, (depth, half_w - 0.03, (torso_top - torso_bot) / 2 + 0.05))
    body["shoulders"] = _capsule((0, half_w - 0.06, shoulder_z - 0.05), (0, -(half_w - 0.06), shoulder_z - 0.05), 0.06 * style["girth"])
    body["pelvis"] = ((0, 0, hip_z + 0.03), unit, (depth * 0.9, half_w * 0.78, 0.1))
    hand_z = 0.39 * H
    spread = style["arm_spread"]
    for side, sgn in (("l", 1), ("r", -1)):
        top = (0.0, sgn * (half_w - 0.04), shoulder_z - 0.06)
        hand = (0.03, sgn * (half_w - 0.02 + spread), hand_z + arm_r)
        body[f"arm_{side}"] = _capsule(top, hand, arm_r)
        body[f"hand_{side}"] = ((hand[0], hand[1], hand_z), unit, (0.045, 0, 0))
        foot_y = sgn * 0.1 * style["girth"]
        body[f"leg_{side}"] = _capsule((0, foot_y, hip_z), (0, foot_y, 0.08), leg_r)
        body[f"shoe_{side}"] = ((0.05, foot_y, 0.04), unit, (0.13, 0.055, 0.045))
    neck_bot = shoulder_z - 0.04
    neck_top = hc - 0.07
    body["neck"] = _capsule((0, 0, neck_bot), (-0.01, 0, neck_top), 0.05)
    # A soft dark patch on the floor stands in for the shadow (shadow maps cost 5-20x); render()
    # keeps it on the floor when the body drops in a crouch.
    body["shadow"] = ((0.02, 0, SHADOW_Z), unit, (half_w + 0.08, 0.001, 0))

    a, b, c = HEAD_SEMI
    head = {}
    hidden = ((0, 0, HIDDEN_Z), unit, (0.01, 0.01, 0.01))
    head["head"] = ((0, 0, 0), unit, HEAD_SEMI)
    # Hair covers the back and the top; the face is the front part of the head left uncovered.
    hair_front = style["hair_front"]
    hx = (a + hair_front) / 2.0 + 0.01
    head["hair"] = ((-(hx - hair_front), 0, 0.018), unit, (hx, b + 0.008, c + 0.008))
    hair = style["hair"]
    head["hair_long"] = ((-0.05, 0, -0.1), unit, (0.07, b + 0.01, 0.16)) if hair == "long" else hidden
    head["bun"] = ((-0.1, 0, 0.06), unit, (0.045, 0, 0)) if hair == "bun" else hidden
    # A beard wraps the chin and jaw (it must stand out of the head's surface there: x = 0.08 at z = -0.07).
    head["beard"] = ((0.042, 0, -0.072), unit, (0.052, b - 0.012, 0.05)) if style["beard"] else hidden
    head["ear_l"] = ((-0.005, b - 0.005, 0.0), unit, (0.02, 0.012, 0.032))
    head["ear_r"] = ((-0.005, -(b - 0.005), 0.0), unit, (0.02, 0.012, 0.032))

    def on_surface(y, z):  # x of the ellipsoid's front surface at (y, z)
        return a * math.sqrt(max(1.0 - (y / b) ** 2 - (z / c) ** 2, 0.0))

    eye_y, eye_z = 0.032, 0.022
    ex = on_surface(eye_y, eye_z) - 0.006
    head["eye_l"] = ((ex, eye_y, eye_z), unit, (0.014, 0, 0))
    head["eye_r"] = ((ex, -eye_y, eye_z), unit, (0.014, 0, 0))
    bx = on_surface(eye_y, eye_z + 0.025) - 0.002
    head["brow_l"] = _capsule((bx, eye_y + 0.015, eye_z + 0.026), (bx, eye_y - 0.017, eye_z + 0.03), 0.006)
    head["brow_r"] = _capsule((bx, -(eye_y + 0.015), eye_z + 0.026), (bx, -(eye_y - 0.017), eye_z + 0.03), 0.006)
    nx = on_surface(0.0, -0.01)
    head["nose"] = ((nx + 0.002, 0, -0.01), _quat_from_z((0.3, 0, 1)), (0.014, 0.016, 0.03))
    mz = -0.058
    mx = on_surface(0.0, mz) - 0.004
    head["mouth"] = _capsule((mx, 0.022, mz), (mx, -0.022, mz), 0.008)
    if style["glasses"]:
        gx = ex + 0.014
        head["glasses"] = _capsule((gx - 0.004, eye_y + 0.03, eye_z + 0.004), (gx - 0.004, -(eye_y + 0.03), eye_z + 0.004), 0.007)
    else:
        head["glasses"] = hidden
    if look.headwear == "cap":
        # The crown must enclose the hair's top (centre 0.018 + semi 0.126 = 0.144 above the centre).
        head["cap"] = ((-0.008, 0, 0.06), unit, (a + 0.012, b + 0.014, 0.092))
        head["visor"] = ((a + 0.035, 0, 0.052), _quat_from_z((-0.15, 0, 1)), (0.06, 0.07, 0.007))
    else:
        head["cap"] = hidden
        head["visor"] = hidden
    if look.headwear == "headband":
        head["band"] = ((-0.012, 0, 0.05), unit, (a + 0.02, b + 0.018, 0.016))
    else:
        head["band"] = hidden
    return body, head



def _rgba(rgb, alpha: float = 1.0) -> np.ndarray:
    out = np.clip(np.asarray(rgb, dtype=float)[:3], 0.0, 1.0)
    # MuJoCo substitutes the material's colour for geoms whose rgba is exactly the default grey.
    if np.allclose(out, 0.5):
        out = out + 1e-3
    return np.array([out[0], out[1], out[2], alpha])


def _shade(rgb, factor: float):
    return tuple(float(np.clip(c * factor, 0.0, 1.0)) for c in rgb)


class Renderer:
    """Renders `Snapshot`s of the room as (height, width, 3) RGB uint8 images from the front camera.

    Not thread-safe; one per process (the GL context is bound to the creating thread).
    """

    def __init__(self, width: int = IMAGE_SHAPE[1], height: int = IMAGE_SHAPE[0], max_people: int = 4,
                 supersample: int = 2, seed: int = 0):
        if width <= 0 or height <= 0 or supersample < 1 or max_people < 1:
            raise ValueError("width, height, supersample and max_people must be positive")
        self.width, self.height = int(width), int(height)
        self.max_people = int(max_people)
        self.supersample = int(supersample)
        self._rw, self._rh = self.width * self.supersample, self.height * self.supersample
        self.model = mujoco.MjModel.from_xml_string(_scene_xml(self.max_people, self._rw, self._rh))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        self._bid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        self._mocap = lambda name: int(m.body_mocapid[self._bid(name)])
        self._lid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, n) for n in ("overhead0", "overhead1", "spot0", "spot1")]
        self._drone = self._mocap("drone")
        self._people = [(self._mocap(f"p{p}_body"), self._mocap(f"p{p}_head")) for p in range(self.max_people)]
        self._person_geoms = [
            ({n: self._gid(f"p{p}_{n}") for n in _BODY_PARTS}, {n: self._gid(f"p{p}_{n}") for n in _HEAD_PARTS})
            for p in range(self.max_people)
        ]
        # Person geoms are placed per look; the compiler marked them "same frame as the body", which
        # makes kinematics ignore geom_pos/geom_quat.
        for body_geoms, head_geoms in self._person_geoms:
            for g in (*body_geoms.values(), *head_geoms.values()):
                m.geom_sameframe[g] = 0
        # Per slot: its geom ids and the group each gets while the slot is in use (hidden parts: none).
        self._slot_geoms = [
            (np.array([*bg.values(), *hg.values()]), np.zeros(len(bg) + len(hg), dtype=m.geom_group.dtype))
            for bg, hg in self._person_geoms
        ]
        self._shadow_geoms = [bg["shadow"] for bg, _ in self._person_geoms]
        self._glow_geoms = [self._gid(f"window{i}_glass") for i in range(N_WINDOWS)]
        self._lamp_geoms = [self._gid(f"lamp{i}_panel") for i in range(2)]
        self._screen_geoms = [self._gid(f"desk{i}_screen") for i in range(N_DESKS)]

        self._lock = threading.Lock()
        self._gl = _gl_context_class()(self._rw, self._rh)
        with self._current():
            self._ctx = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_50)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(m, maxgeom=1000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._scene.flags[flag] = 0
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 1
        self._opt.geomgroup[HIDDEN_GROUP] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front")
        self._viewport = mujoco.MjrRect(0, 0, self._rw, self._rh)
        self._rgb = np.empty((self._rh, self._rw, 3), dtype=np.uint8)

        self._slot_look: list[PersonLook | None] = [None] * self.max_people
        self._look_slot: dict[PersonLook, int] = {}
        self._styles: list[dict] = []
        self.new_session([], np.random.default_rng(seed))

    # ----------------------------------------------------------------------------------------- session
    def new_session(self, looks, rng: np.random.Generator) -> None:
        """Vary the room and the people's styles for a new session; `looks` get pool slots in order.

        A person keeps their slot (hence their style: hair length, sleeves, shoes) whenever their look
        appears in a snapshot, whatever their index there; looks not given here take a free slot.
        Pixels after this depend only on this rng's draws and the snapshots rendered.
        """
        looks = list(looks)
        if len(looks) > self.max_people:
            raise ValueError(f"{len(looks)} looks but the renderer's pool has {self.max_people} people")
        self._styles = [
            {
                "depth": float(rng.uniform(0.10, 0.14)),
                "girth": float(rng.uniform(0.9, 1.15)),
                "arm_spread": float(rng.uniform(0.0, 0.08)),
                "hair_front": float(rng.uniform(-0.02, 0.03)),
                "hair": str(rng.choice(["short", "long", "bun"], p=[0.6, 0.28, 0.12])),
                "beard": bool(rng.random() < 0.15),
                "glasses": bool(rng.random() < 0.25),
                "sleeves": bool(rng.random() < 0.7),
                "shoes": tuple(float(v) for v in rng.uniform(0.05, 0.35, 3)),
            }
            for _ in range(self.max_people)
        ]
        self._slot_look = [None] * self.max_people
        self._look_slot = {}
        for slot, look in enumerate(looks):
            self._apply_look(slot, look)
            self._look_slot.setdefault(look, slot)
        self._randomise_room(rng)
        self._randomise_lights(rng)

    def _apply_look(self, slot: int, look: PersonLook) -> None:
        m = self.model
        style = self._styles[slot]
        body_geoms, head_geoms = self._person_geoms[slot]
        body, head = _person_layout(look, style)
        for geoms, layout in ((body_geoms, body), (head_geoms, head)):
            for name, (pos, quat, size) in layout.items():
                g = geoms[name]
                m.geom_pos[g] = pos
                m.geom_quat[g] = quat
                m.geom_size[g] = size
        ids, groups = self._slot_geoms[slot]
        groups[:] = [HIDDEN_GROUP if layout[name][0][2] == HIDDEN_Z else 0
                     for layout, names in ((body, body_geoms), (head, head_geoms)) for name in names]
        sleeve = look.shirt if style["sleeves"] else look.skin
        colours = {
            "torso": look.shirt, "shoulders": look.shirt, "pelvis": look.trousers,
            "arm_l": sleeve, "arm_r": sleeve, "hand_l": look.skin, "hand_r": look.skin,
            "leg_l": look.trousers, "leg_r": look.trousers, "shoe_l": style["shoes"], "shoe_r": style["shoes"],
            "neck": look.skin, "shadow": (0.0, 0.0, 0.0),
            "head": look.skin, "hair": look.hair, "hair_long": look.hair, "bun": look.hair,
            "beard": _shade(look.hair, 0.9), "glasses": (0.05, 0.05, 0.06),
            "ear_l": _shade(look.skin, 0.92), "ear_r": _shade(look.skin, 0.92),
            "eye_l": (0.08, 0.06, 0.05), "eye_r": (0.08, 0.06, 0.05),
            "brow_l": _shade(look.hair, 0.8), "brow_r": _shade(look.hair, 0.8),
            "nose": _shade(look.skin, 0.93), "mouth": (0.55 * look.skin[0], 0.25 * look.skin[1], 0.25 * look.skin[2]),
            "cap": look.headwear_color, "visor": look.headwear_color, "band": look.headwear_color,
        }
        for geoms in (body_geoms, head_geoms):
            for name, g in geoms.items():
                m.geom_rgba[g] = _rgba(colours[name], SHADOW_ALPHA if name == "shadow" else 1.0)
        self._slot_look[slot] = look

    def _randomise_room(self, rng: np.random.Generator) -> None:
        m = self.model
        # Floor, walls and ceiling textures: procedural, uploaded to the GL context.
        floor_kind = rng.choice(["planks", "tiles", "carpet"])
        self._set_texture("tex_floor", _floor_texture(rng, str(floor_kind)))
        for name in ("tex_wall0", "tex_wall1"):
            self._set_texture(name, _wall_texture(rng))
        self._set_texture("tex_ceiling", _ceiling_texture(rng))
        # Slots along the walls: 4 walls x 5 slots of 2 m; floor items, a door, windows and posters.
        slots = [(w, k) for w in range(4) for k in range(5)]
        order = rng.permutation(len(slots))
        floor_items = ([f"desk{i}" for i in range(N_DESKS)] + [f"shelf{i}" for i in range(N_SHELVES)] + ["plant"]
                       + [f"box{i}" for i in range(N_BOXES)])
        n_floor = len(floor_items)
        taken = [slots[i] for i in order[:n_floor]]
        free = [slots[i] for i in order[n_floor:]]
        for name, (w, k) in zip(floor_items, taken):
            depth = {"desk": 0.42, "shel": 0.2, "plan": 0.4, "box": 0.3}[name.rstrip("0123456789")[:4]]
            pos, quat = _wall_frame(w, -4.0 + 2.0 * k + float(rng.uniform(-0.3, 0.3)), depth)
            self.data.mocap_pos[self._mocap(name)] = (pos[0], pos[1], 0.0)
            self.data.mocap_quat[self._mocap(name)] = _quat_mul(quat, _quat_yaw(float(rng.uniform(-0.08, 0.08))))
        wall_items = ["door"] + [f"window{i}" for i in range(N_WINDOWS)] + [f"poster{i}" for i in range(N_POSTERS)]
        # Windows and posters may hang above floor items; the door needs a free slot.
        door_slot = free[0]
        rest = [s for s in slots if s != door_slot]
        rest_order = rng.permutation(len(rest))
        for name, slot in zip(wall_items, [door_slot] + [rest[i] for i in rest_order]):
            w, k = slot
            z = {"door": 1.0, "wind": float(rng.uniform(1.45, 1.75)), "post": float(rng.uniform(1.4, 1.8))}[name[:4]]
            pos, quat = _wall_frame(w, -4.0 + 2.0 * k + float(rng.uniform(-0.4, 0.4)), 0.0)
            # Wall items: local z out of the wall, local y up.
            self.data.mocap_pos[self._mocap(name)] = (pos[0], pos[1], z)
            self.data.mocap_quat[self._mocap(name)] = _quat_mul(quat, _WALL_ITEM_QUAT)
        # Colours of furniture and wall items.
        wood = _rgb_jitter(rng, rng.choice([(0.72, 0.6, 0.45), (0.85, 0.85, 0.82), (0.35, 0.25, 0.18), (0.5, 0.52, 0.55)]), 0.06)
        for i in range(N_DESKS):
            m.geom_rgba[self._gid(f"desk{i}_top")] = _rgba(wood)
            m.geom_rgba[self._gid(f"desk{i}_seat")] = _rgba(_rgb_jitter(rng, (0.2, 0.2, 0.25), 0.1))
            m.geom_rgba[self._gid(f"desk{i}_back")] = m.geom_rgba[self._gid(f"desk{i}_seat")]
            on = rng.random() < 0.8
            col = _rgb_jitter(rng, rng.choice([(0.35, 0.5, 0.75), (0.85, 0.88, 0.9), (0.2, 0.25, 0.3)]), 0.08)
            m.geom_rgba[self._screen_geoms[i]] = _rgba(col if on else (0.03, 0.03, 0.04))
        for i in range(N_SHELVES):
            m.geom_rgba[self._gid(f"shelf{i}_case")] = _rgba(_rgb_jitter(rng, wood, 0.1))
            for k in range(3):
                m.geom_rgba[self._gid(f"shelf{i}_books{k}")] = _rgba(rng.uniform(0.1, 0.8, 3))
        for i in range(N_POSTERS):
            m.geom_rgba[self._gid(f"poster{i}_bg")] = _rgba(rng.uniform(0.5, 0.95, 3))
            m.geom_rgba[self._gid(f"poster{i}_fig")] = _rgba(rng.uniform(0.05, 0.8, 3))
            m.geom_size[self._gid(f"poster{i}_bg")][:2] = rng.uniform((0.3, 0.25), (0.7, 0.45))
            m.geom_size[self._gid(f"poster{i}_fig")][:2] = m.geom_size[self._gid(f"poster{i}_bg")][:2] * rng.uniform(0.3, 0.8, 2)
        m.geom_rgba[self._gid("door_leaf")] = _rgba(_rgb_jitter(rng, rng.choice([(0.5, 0.35, 0.2), (0.85, 0.85, 0.8), (0.3, 0.35, 0.45)]), 0.05))
        sky = _rgb_jitter(rng, (0.85, 0.9, 1.0), 0.08)
        for i, g in enumerate(self._glow_geoms):
            m.geom_rgba[g] = _rgba(sky)
            m.geom_size[g][:2] = rng.uniform((0.4, 0.4), (0.75, 0.6))
            m.geom_size[self._gid(f"window{i}_frame")][:2] = m.geom_size[g][:2] + 0.05
            m.geom_size[self._gid(f"window{i}_bar")][1] = m.geom_size[g][1]
        for i in range(N_BOXES):
            g = self._gid(f"box{i}_box")
            size = rng.uniform((0.15, 0.2, 0.15), (0.3, 0.45, 0.5))
            m.geom_size[g] = size
            m.geom_pos[g] = (0.0, 0.0, size[2])
            kind = rng.integers(3)  # cardboard, a grey cabinet, a coloured bin
            base = ((0.6, 0.45, 0.3), (0.55, 0.56, 0.58), tuple(rng.uniform(0.1, 0.8, 3)))[kind]
            m.geom_rgba[g] = _rgba(_rgb_jitter(rng, base, 0.05))
        m.geom_rgba[self._gid("plant_leaves")] = _rgba(_rgb_jitter(rng, (0.2, 0.45, 0.2), 0.08))
        self._window_rgba = m.geom_rgba[self._glow_geoms].copy()
        self._screen_rgba = m.geom_rgba[self._screen_geoms].copy()

    def _randomise_lights(self, rng: np.random.Generator) -> None:
        m = self.model
        warmth = float(rng.uniform(-0.08, 0.08))
        tint = np.array([1.0 + warmth, 1.0, 1.0 - warmth])
        level = float(rng.uniform(0.75, 1.15))
        for k, lid in enumerate(self._lid[:2]):
            x = (-2.0 if k == 0 else 2.0) + float(rng.uniform(-1.0, 1.0))
            y = float(rng.uniform(-1.5, 1.5))
            m.light_pos[lid] = (x, y, ROOM_HEIGHT - 0.05)
            self.data.mocap_pos[self._mocap(f"lamp{k}")] = (x, y, ROOM_HEIGHT)
            self.data.mocap_quat[self._mocap(f"lamp{k}")] = _quat_yaw(float(rng.choice([0.0, math.pi / 2])))
        self._base_diffuse = np.array([tint * 0.36 * level, tint * 0.36 * level, tint * 0.38 * level, tint * 0.38 * level])
        # Fixed-function spot lights cut their ambient term outside the cone, so indirect light (what
        # the walls bounce around) goes into the headlight's ambient, which has no cone; the headlight's
        # diffuse stays 0 so nothing depends on the camera's pose.
        self._base_ambient = np.array([tint * 0.19 * level, tint * 0.19 * level, tint * 0.07, tint * 0.07])
        self._base_specular = np.full((4, 3), 0.08)

    def _set_texture(self, name: str, pixels: np.ndarray) -> None:
        m = self.model
        t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, name)
        adr, w, h, c = m.tex_adr[t], m.tex_width[t], m.tex_height[t], m.tex_nchannel[t]
        m.tex_data[adr : adr + w * h * c] = np.ascontiguousarray(pixels[:h, :w, :c]).reshape(-1)
        with self._current():
            mujoco.mjr_uploadTexture(m, self._ctx, t)

    # ------------------------------------------------------------------------------------------ render
    def render(self, snapshot: Snapshot) -> np.ndarray:
        """The (height, width, 3) RGB uint8 image the front camera sees."""
        m, d = self.model, self.data
        people = snapshot.people
        if len(people) > self.max_people:
            raise ValueError(f"snapshot has {len(people)} people but the renderer's pool has {self.max_people}")
        slots = self._assign_slots([look for look, _ in people])
        placed = dict(zip(slots, people))
        for slot, (mb, mh) in enumerate(self._people):
            if slot in placed:
                look, state = placed[slot]
                if self._slot_look[slot] != look:
                    self._apply_look(slot, look)
                drop = CROUCH_DROP * float(np.clip(state.crouch, 0.0, 1.0))
                d.mocap_pos[mb] = (state.x, state.y, -drop)
                m.geom_pos[self._shadow_geoms[slot], 2] = SHADOW_Z + drop
                d.mocap_quat[mb] = _quat_yaw(state.body_yaw)
                d.mocap_pos[mh] = head_centre(look, state)
                d.mocap_quat[mh] = _quat_yaw(state.head_yaw)
                ids, groups = self._slot_geoms[slot]
                m.geom_group[ids] = groups
            else:
                d.mocap_pos[mb] = (0.0, 0.0, HIDDEN_Z)
                d.mocap_pos[mh] = (0.0, 0.0, HIDDEN_Z)
                m.geom_group[self._slot_geoms[slot][0]] = HIDDEN_GROUP
        cam = snapshot.camera
        d.mocap_pos[self._drone] = (cam.x, cam.y, cam.z)
        d.mocap_quat[self._drone] = _quat_yaw(cam.yaw)
        self._set_lights(snapshot.lighting)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        with self._current():
            mujoco.mjv_updateScene(m, d, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(self._viewport, self._scene, self._ctx)
            mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._ctx)
            frame = self._rgb[::-1]  # GL rows run bottom-up
            if (self.height, self.width) == IMAGE_SHAPE[:2]:
                return preprocess(frame, color="rgb")
            return cv2.resize(np.ascontiguousarray(frame), (self.width, self.height), interpolation=cv2.INTER_AREA)

    def _assign_slots(self, looks) -> list[int]:
        """A pool slot per person: their session slot if they have one, else a slot nobody claims."""
        slots: list[int | None] = []
        used = set()
        for look in looks:
            slot = self._look_slot.get(look)
            if slot is None or slot in used:
                slots.append(None)
            else:
                slots.append(slot)
                used.add(slot)
        claimed = set(self._look_slot.values())
        spare = [s for s in range(self.max_people) if s not in used and s not in claimed]
        spare += [s for s in range(self.max_people) if s not in used and s in claimed]
        for i, slot in enumerate(slots):
            if slot is None:
                slots[i] = spare.pop(0)
                used.add(slots[i])
        return slots  # type: ignore[return-value]

    def _set_lights(self, lighting) -> None:
        m = self.model
        on = (*lighting.overhead_on, *lighting.spot_on)
        scale = DARK_FACTOR if lighting.dark else 1.0
        ambient = np.full(3, 0.03)  # never pitch black: some light leaks in from outside
        for k, lid in enumerate(self._lid):
            m.light_active[lid] = bool(on[k])
            col = np.ones(3) if k < 2 else np.clip(np.asarray(lighting.spot_color[k - 2], float), 0.0, 1.0)
            m.light_diffuse[lid] = self._base_diffuse[k] * col * scale
            m.light_ambient[lid] = 0.0
            m.light_specular[lid] = self._base_specular[k] * col * scale
            if on[k]:
                ambient = ambient + self._base_ambient[k] * col
        m.vis.headlight.ambient = ambient * scale
        for k in range(2):
            pos = np.asarray(lighting.spot_pos[k], float)
            lid = self._lid[2 + k]
            m.light_pos[lid] = pos
            # Aim at the middle of the room at head height; straight down when right above it.
            aim = np.array([0.0, 0.0, 1.2]) - pos
            if np.linalg.norm(aim[:2]) < 0.5:
                aim = np.array([0.0, 0.0, -1.0])
            m.light_dir[lid] = aim / np.linalg.norm(aim)
        m.geom_rgba[self._glow_geoms] = self._window_rgba * np.array([scale, scale, scale, 1.0])
        for k, g in enumerate(self._lamp_geoms):
            level = scale if on[k] else 0.0
            m.geom_rgba[g] = (0.25 + 0.75 * level, 0.25 + 0.75 * level, 0.24 + 0.71 * level, 1.0)
        screen = SCREEN_DARK_FACTOR if lighting.dark else 1.0
        m.geom_rgba[self._screen_geoms] = self._screen_rgba * np.array([screen, screen, screen, 1.0])

    @contextlib.contextmanager
    def _current(self):
        """The GL context, current in this thread for the block only: an EGL context current in one
        thread cannot be made current in another, and callers may render from a worker thread."""
        with self._lock:
            if getattr(self, "_ctx", "") is None:
                raise RuntimeError("the renderer is closed")
            self._gl.make_current()
            try:
                yield
            finally:
                _release_current(self._gl)

    def close(self) -> None:
        if getattr(self, "_ctx", None) is not None:
            with self._current():
                self._ctx.free()
            self._ctx = None
            self._gl.free()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may be gone already
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# Wall items are planes (normal = local z): turn local z onto the body's +x (into the room), local y up.
_WALL_ITEM_QUAT = np.array([0.5, 0.5, 0.5, 0.5])


def _wall_frame(wall: int, along: float, off: float):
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
    return np.array(pos), _quat_yaw(yaw)


def _rgb_jitter(rng, rgb, amount):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in rgb)


def _noise(rng, size, scale):
    """Smooth-ish noise: coarse random grid upsampled, plus fine grain."""
    coarse = rng.normal(0, 1, (size // 16, size // 16)).astype(np.float32)
    smooth = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    return scale * smooth + 0.3 * scale * rng.normal(0, 1, (size, size)).astype(np.float32)


def _to_u8(img) -> np.ndarray:
    return np.clip(np.asarray(img) * 255.0, 0, 255).astype(np.uint8)


def _floor_texture(rng, kind: str) -> np.ndarray:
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
        base = np.array(rng.uniform(0.35, 0.7, 3)) if rng.random() < 0.5 else np.full(3, rng.uniform(0.4, 0.72))
        img = np.tile(base, (n, n, 1)).astype(np.float32)
        step = n // 4
        img[::step] *= 0.65
        img[:, ::step] *= 0.65
        img *= (1.0 + _noise(rng, n, 0.03))[..., None]
    else:
        carpets = [(0.35, 0.35, 0.38), (0.25, 0.3, 0.4), (0.4, 0.33, 0.25), (0.5, 0.45, 0.38), (0.28, 0.33, 0.28),
                   (0.42, 0.22, 0.2), (0.2, 0.2, 0.22)]
        base = np.array(_rgb_jitter(rng, carpets[int(rng.integers(len(carpets)))], 0.04))
        img = np.tile(base, (n, n, 1)).astype(np.float32)
        img *= (1.0 + _noise(rng, n, 0.08))[..., None]
    return _to_u8(img)


def _wall_texture(rng) -> np.ndarray:
    n = TEX_SIZE
    palette = [(0.85, 0.83, 0.78), (0.75, 0.8, 0.82), (0.9, 0.88, 0.8), (0.7, 0.72, 0.68), (0.8, 0.7, 0.6), (0.55, 0.62, 0.7), (0.6, 0.68, 0.55)]
    base = np.array(_rgb_jitter(rng, palette[int(rng.integers(len(palette)))], 0.05))
    img = np.tile(base, (n, n, 1)).astype(np.float32)
    img *= (1.0 + _noise(rng, n, 0.025))[..., None]
    if rng.random() < 0.35:  # a two-tone wall: darker lower part
        low = np.array(_rgb_jitter(rng, base * 0.75, 0.05))
        img[int(n * 0.62):] = low * (1.0 + _noise(rng, n, 0.02)[int(n * 0.62):, :, None])
    return _to_u8(img)


def _ceiling_texture(rng) -> np.ndarray:
    n = TEX_SIZE
    img = np.full((n, n, 3), float(rng.uniform(0.8, 0.95)), dtype=np.float32)
    img *= (1.0 + _noise(rng, n, 0.02))[..., None]
    step = n // 2
    img[::step] *= 0.8
    img[:, ::step] *= 0.8
    return _to_u8(img)
