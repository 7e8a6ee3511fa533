"""The MuJoCo scene and its headless renderer: a 10 x 10 m room, a pool of people, four lights.

One MJCF model is compiled once per `Renderer`; everything that varies afterwards (appearance per
session, poses and lights per frame) is written into the model's arrays, because a recompile costs
about 25 ms and would change the number of bodies. The classic OpenGL renderer runs on Mesa llvmpipe through EGL; the settings that make it
fast (no shadows, coarse tessellation, no MSAA, planes for large surfaces, spot lights) are fixed here.
The room and the people's geometry are described in `follower.sim.scene`.

Each person is two mocap bodies: the body (torso, arms, legs, neck; yaw = body_yaw) and the head
(centred exactly at `state.head_centre`, yaw = head_yaw), so `core.camera.project` of the relative head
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
from follower.sim.scene import (  # noqa: E402
    BODY_PARTS,
    HEAD_PARTS,
    HIDDEN_GROUP,
    HIDDEN_Z,
    N_BOXES,
    N_DESKS,
    N_POSTERS,
    N_SHELVES,
    N_WINDOWS,
    ROOM_HEIGHT,
    SHADOW_ALPHA,
    SHADOW_Z,
    WALL_ITEM_QUAT,
    ceiling_texture,
    draw_style,
    floor_texture,
    head_top,
    pattern_texture,
    person_layout,
    quat_head,
    quat_mul,
    quat_yaw,
    rgb_jitter,
    rgba,
    scene_xml,
    shade,
    wall_frame,
    wall_texture,
)
from follower.core.camera import CAMERA_HFOV_DEG, vertical_fov_deg  # noqa: E402
from follower.sim.state import (  # noqa: E402
    CROUCH_DROP,
    Lighting,
    PersonLook,
    Snapshot,
    head_centre,
)
from follower.video.preprocess import preprocess  # noqa: E402

SCREEN_DARK_FACTOR = 0.25  # screens keep glowing a little in the dark (at the default dark level)
DEFAULT_DARK_LEVEL = Lighting.dark_level
JACKETS = ((0.12, 0.14, 0.22), (0.08, 0.08, 0.08), (0.35, 0.35, 0.36), (0.35, 0.25, 0.18), (0.3, 0.32, 0.2), (0.7, 0.62, 0.5))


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
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.max_people, self._rw, self._rh))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        self._bid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        self._mocap = lambda name: int(m.body_mocapid[self._bid(name)])
        self._lid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, n) for n in ("overhead0", "overhead1", "spot0", "spot1")]
        self._drone = self._mocap("drone")
        self._people = [(self._mocap(f"p{p}_body"), self._mocap(f"p{p}_head")) for p in range(self.max_people)]
        self._person_geoms = [
            ({n: self._gid(f"p{p}_{n}") for n in BODY_PARTS}, {n: self._gid(f"p{p}_{n}") for n in HEAD_PARTS})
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
        self._skin_mat = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "skin")
        self._top_mat = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, f"p{p}_top") for p in range(self.max_people)]
        self._glow_geoms = [self._gid(f"window{i}_glass") for i in range(N_WINDOWS)]
        self._lamp_geoms = [self._gid(f"lamp{i}_panel") for i in range(2)]
        self._screen_geoms = [self._gid(f"desk{i}_screen") for i in range(N_DESKS)]

        self._lock = threading.RLock()  # one frame or session change at a time, from any thread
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
        # Sines and cosines of the half fields of view (horizontal, vertical) for `_may_be_seen`.
        half_h = math.radians(CAMERA_HFOV_DEG) / 2.0
        half_v = math.radians(vertical_fov_deg(self._rw, self._rh)) / 2.0
        self._frustum = (math.sin(half_h), math.cos(half_h), math.sin(half_v), math.cos(half_v))
        self._rgb = np.empty((self._rh, self._rw, 3), dtype=np.uint8)

        self.cull = True  # skip people wholly outside the view (same pixels; off only to check that)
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
        with self._lock:
            self._new_session(looks, rng)

    def _new_session(self, looks, rng: np.random.Generator) -> None:
        looks = list(looks)
        if len(looks) > self.max_people:
            raise ValueError(f"{len(looks)} looks but the renderer's pool has {self.max_people} people")
        self._styles = [draw_style(rng, JACKETS) for _ in range(self.max_people)]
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
        body, head = person_layout(look, style)
        for geoms, layout in ((body_geoms, body), (head_geoms, head)):
            for name, (pos, quat, size) in layout.items():
                g = geoms[name]
                m.geom_pos[g] = pos
                m.geom_quat[g] = quat
                m.geom_size[g] = size
        ids, groups = self._slot_geoms[slot]
        groups[:] = [HIDDEN_GROUP if layout[name][0][2] == HIDDEN_Z else 0
                     for layout, names in ((body, body_geoms), (head, head_geoms)) for name in names]
        top = style["jacket"] or look.shirt
        # Garments carry their colour and pattern in the slot's texture; their rgba stays white.
        self._set_texture(f"tex_p{slot}_top", pattern_texture(top, style["top_pattern"]))
        self._set_texture(f"tex_p{slot}_bottom", pattern_texture(look.trousers, style["bottom_pattern"]))
        white = (1.0, 1.0, 1.0)
        bare_arms = not (style["sleeves"] or style["jacket"])
        for arm in ("arm_l", "arm_r"):
            m.geom_matid[body_geoms[arm]] = self._skin_mat if bare_arms else self._top_mat[slot]
        sleeve = look.skin if bare_arms else white
        colours = {
            "torso": white, "shoulders": white, "chest": look.shirt, "pelvis": white,
            "arm_l": sleeve, "arm_r": sleeve, "hand_l": look.skin, "hand_r": look.skin,
            "leg_l": white, "leg_r": white, "shoe_l": style["shoes"], "shoe_r": style["shoes"],
            "neck": look.skin, "shadow": (0.0, 0.0, 0.0),
            "scarf": style["scarf"] or white, "strap_l": style["straps"] or white, "strap_r": style["straps"] or white,
            "head": look.skin, "hair": look.hair, "hair_long": look.hair, "bun": look.hair, "ponytail": look.hair,
            "beard": shade(look.hair, 0.9), "glasses": (0.05, 0.05, 0.06),
            "ear_l": shade(look.skin, 0.92), "ear_r": shade(look.skin, 0.92),
            "eye_l": (0.08, 0.06, 0.05), "eye_r": (0.08, 0.06, 0.05),
            "brow_l": shade(look.hair, 0.8), "brow_r": shade(look.hair, 0.8),
            "nose": shade(look.skin, 0.93), "mouth": (0.55 * look.skin[0], 0.25 * look.skin[1], 0.25 * look.skin[2]),
            "cap": look.headwear_color, "visor": look.headwear_color, "band": look.headwear_color,
            "beanie": look.headwear_color,
            "phones": style["headphones"] or white, "cup_l": style["headphones"] or white, "cup_r": style["headphones"] or white,
        }
        for geoms in (body_geoms, head_geoms):
            for name, g in geoms.items():
                m.geom_rgba[g] = rgba(colours[name], SHADOW_ALPHA if name == "shadow" else 1.0)
        self._slot_look[slot] = look

    def head_top(self, look: PersonLook) -> float:
        """How far the top of `look`'s silhouette is above their head's centre in this session, m."""
        slot = self._look_slot.get(look)
        if slot is None:
            raise KeyError("this look has no slot in the session")
        return head_top(self._styles[slot], look.headwear)

    def _randomise_room(self, rng: np.random.Generator) -> None:
        m = self.model
        # Floor, walls and ceiling textures: procedural, uploaded to the GL context.
        floor_kind = rng.choice(["planks", "tiles", "carpet"])
        self._set_texture("tex_floor", floor_texture(rng, str(floor_kind)))
        for name in ("tex_wall0", "tex_wall1"):
            self._set_texture(name, wall_texture(rng))
        self._set_texture("tex_ceiling", ceiling_texture(rng))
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
            pos, quat = wall_frame(w, -4.0 + 2.0 * k + float(rng.uniform(-0.3, 0.3)), depth)
            self.data.mocap_pos[self._mocap(name)] = (pos[0], pos[1], 0.0)
            self.data.mocap_quat[self._mocap(name)] = quat_mul(quat, quat_yaw(float(rng.uniform(-0.08, 0.08))))
        wall_items = ["door"] + [f"window{i}" for i in range(N_WINDOWS)] + [f"poster{i}" for i in range(N_POSTERS)]
        # Windows and posters may hang above floor items; the door needs a free slot.
        door_slot = free[0]
        rest = [s for s in slots if s != door_slot]
        rest_order = rng.permutation(len(rest))
        for name, slot in zip(wall_items, [door_slot] + [rest[i] for i in rest_order]):
            w, k = slot
            z = {"door": 1.0, "wind": float(rng.uniform(1.45, 1.75)), "post": float(rng.uniform(1.4, 1.8))}[name[:4]]
            pos, quat = wall_frame(w, -4.0 + 2.0 * k + float(rng.uniform(-0.4, 0.4)), 0.0)
            # Wall items: local z out of the wall, local y up.
            self.data.mocap_pos[self._mocap(name)] = (pos[0], pos[1], z)
            self.data.mocap_quat[self._mocap(name)] = quat_mul(quat, WALL_ITEM_QUAT)
        # Colours of furniture and wall items.
        wood = rgb_jitter(rng, rng.choice([(0.72, 0.6, 0.45), (0.85, 0.85, 0.82), (0.35, 0.25, 0.18), (0.5, 0.52, 0.55)]), 0.06)
        for i in range(N_DESKS):
            m.geom_rgba[self._gid(f"desk{i}_top")] = rgba(wood)
            m.geom_rgba[self._gid(f"desk{i}_seat")] = rgba(rgb_jitter(rng, (0.2, 0.2, 0.25), 0.1))
            m.geom_rgba[self._gid(f"desk{i}_back")] = m.geom_rgba[self._gid(f"desk{i}_seat")]
            on = rng.random() < 0.8
            col = rgb_jitter(rng, rng.choice([(0.35, 0.5, 0.75), (0.85, 0.88, 0.9), (0.2, 0.25, 0.3)]), 0.08)
            m.geom_rgba[self._screen_geoms[i]] = rgba(col if on else (0.03, 0.03, 0.04))
        for i in range(N_SHELVES):
            m.geom_rgba[self._gid(f"shelf{i}_case")] = rgba(rgb_jitter(rng, wood, 0.1))
            for k in range(3):
                m.geom_rgba[self._gid(f"shelf{i}_books{k}")] = rgba(rng.uniform(0.1, 0.8, 3))
        for i in range(N_POSTERS):
            m.geom_rgba[self._gid(f"poster{i}_bg")] = rgba(rng.uniform(0.5, 0.95, 3))
            m.geom_rgba[self._gid(f"poster{i}_fig")] = rgba(rng.uniform(0.05, 0.8, 3))
            m.geom_size[self._gid(f"poster{i}_bg")][:2] = rng.uniform((0.3, 0.25), (0.7, 0.45))
            m.geom_size[self._gid(f"poster{i}_fig")][:2] = m.geom_size[self._gid(f"poster{i}_bg")][:2] * rng.uniform(0.3, 0.8, 2)
        m.geom_rgba[self._gid("door_leaf")] = rgba(rgb_jitter(rng, rng.choice([(0.5, 0.35, 0.2), (0.85, 0.85, 0.8), (0.3, 0.35, 0.45)]), 0.05))
        sky = rgb_jitter(rng, (0.85, 0.9, 1.0), 0.08)
        for i, g in enumerate(self._glow_geoms):
            m.geom_rgba[g] = rgba(sky)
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
            m.geom_rgba[g] = rgba(rgb_jitter(rng, base, 0.05))
        m.geom_rgba[self._gid("plant_leaves")] = rgba(rgb_jitter(rng, (0.2, 0.45, 0.2), 0.08))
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
            self.data.mocap_quat[self._mocap(f"lamp{k}")] = quat_yaw(float(rng.choice([0.0, math.pi / 2])))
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
        with self._lock:
            return self._render(snapshot)

    def _render(self, snapshot: Snapshot) -> np.ndarray:
        m, d = self.model, self.data
        people = snapshot.people
        if len(people) > self.max_people:
            raise ValueError(f"snapshot has {len(people)} people but the renderer's pool has {self.max_people}")
        cam = snapshot.camera
        slots = self._assign_slots([look for look, _ in people])
        placed = {slot: p for slot, p in zip(slots, people) if not self.cull or self._may_be_seen(p[0], p[1], cam)}
        for slot, (mb, mh) in enumerate(self._people):
            if slot in placed:
                look, state = placed[slot]
                if self._slot_look[slot] != look:
                    self._apply_look(slot, look)
                drop = CROUCH_DROP * float(np.clip(state.crouch, 0.0, 1.0))
                d.mocap_pos[mb] = (state.x, state.y, -drop)
                m.geom_pos[self._shadow_geoms[slot], 2] = SHADOW_Z + drop
                d.mocap_quat[mb] = quat_yaw(state.body_yaw)
                d.mocap_pos[mh] = head_centre(look, state)
                d.mocap_quat[mh] = quat_head(state.head_yaw, state.head_pitch, state.head_roll)
                ids, groups = self._slot_geoms[slot]
                m.geom_group[ids] = groups
            else:
                d.mocap_pos[mb] = (0.0, 0.0, HIDDEN_Z)
                d.mocap_pos[mh] = (0.0, 0.0, HIDDEN_Z)
                m.geom_group[self._slot_geoms[slot][0]] = HIDDEN_GROUP
        d.mocap_pos[self._drone] = (cam.x, cam.y, cam.z)
        d.mocap_quat[self._drone] = quat_yaw(cam.yaw)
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

    def _may_be_seen(self, look: PersonLook, state, cam) -> bool:
        """False only when the person's bounding sphere lies wholly outside the view frustum: people
        behind the camera or beside its view then cost nothing (the pixels are the same either way)."""
        half_h = 0.5 * (look.height + 0.1)
        reach = 0.5 * look.width + 0.2  # arms, hands, shoes, visor, long hair, shadow
        radius = math.hypot(half_h, reach) + 0.05
        drop = CROUCH_DROP * float(np.clip(state.crouch, 0.0, 1.0))
        dx, dy, dz = state.x - cam.x, state.y - cam.y, half_h - drop - cam.z
        c, s_ = math.cos(cam.yaw), math.sin(cam.yaw)
        fwd, left = c * dx + s_ * dy, -s_ * dx + c * dy
        sh, ch, sv, cv = self._frustum
        return (fwd > -radius
                and fwd * sh - left * ch > -radius and fwd * sh + left * ch > -radius
                and fwd * sv - dz * cv > -radius and fwd * sv + dz * cv > -radius)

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
        scale = lighting.dark_level if lighting.dark else 1.0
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
        # Screens glow on their own: a deeper dark dims them in proportion.
        screen = SCREEN_DARK_FACTOR * min(1.0, lighting.dark_level / DEFAULT_DARK_LEVEL) if lighting.dark else 1.0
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
