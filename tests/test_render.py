"""The MuJoCo renderer: shape, determinism, and that the head lands where `project` says it does."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # headless, before mujoco is imported
pytest.importorskip("mujoco")  # the `sim` extra; a broken renderer must still fail, not skip

from follower.sim.render import Renderer  # noqa: E402
from follower.sim.state import (  # noqa: E402
    CameraState,
    Lighting,
    PersonLook,
    PersonState,
    Snapshot,
    head_centre,
    relative_pose,
)
from follower.core.camera import focal_length_px, project  # noqa: E402

LOOK = PersonLook(height=1.78, width=0.45, skin=(0.8, 0.6, 0.48), hair=(0.15, 0.1, 0.05),
                  shirt=(0.2, 0.4, 0.75), trousers=(0.2, 0.2, 0.25))
TALL_CAP = PersonLook(height=1.95, width=0.5, skin=(0.5, 0.35, 0.25), hair=(0.05, 0.05, 0.05),
                      shirt=(0.85, 0.2, 0.2), trousers=(0.35, 0.35, 0.4), headwear="cap")
SHORT_BAND = PersonLook(height=1.62, width=0.4, skin=(0.95, 0.8, 0.7), hair=(0.8, 0.6, 0.3),
                        shirt=(0.9, 0.9, 0.85), trousers=(0.1, 0.2, 0.45), headwear="headband")


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(max_people=4, seed=0)
    yield r
    r.close()


def facing(look, x, y, cam_x, cam_y, crouch=0.0, turn=0.0):
    """A person at (x, y) facing the point (cam_x, cam_y), head turned by `turn`."""
    yaw = math.atan2(cam_y - y, cam_x - x)
    return (look, PersonState(x=x, y=y, body_yaw=yaw, head_yaw=yaw + turn, crouch=crouch))


def person_mask(renderer, snap, without):
    """Pixels that change when the people listed in `without` (indices) are removed."""
    kept = tuple(p for i, p in enumerate(snap.people) if i not in without)
    full = renderer.render(snap).astype(int)
    empty = renderer.render(Snapshot(camera=snap.camera, people=kept, lighting=snap.lighting)).astype(int)
    return np.abs(full - empty).sum(axis=2) > 24


def head_top_and_u(mask, u_guess, half_width):
    """Top row of the silhouette near column u_guess and the mean column of its first few rows."""
    cols = slice(max(int(u_guess - half_width), 0), min(int(u_guess + half_width) + 1, mask.shape[1]))
    sub = mask[:, cols]
    rows = np.flatnonzero(sub.any(axis=1))
    assert rows.size, "nothing of the person is visible near the predicted column"
    top = int(rows[0])
    band = sub[top : top + 3]
    ys, xs = np.nonzero(band)
    return top, float(xs.mean() + cols.start + 0.5)


def test_shape_dtype_and_range(renderer):
    renderer.new_session([LOOK], np.random.default_rng(1))
    cam = CameraState(x=-1.5, y=0.0, z=1.65, yaw=0.0)
    img = renderer.render(Snapshot(camera=cam, people=(facing(LOOK, 0, 0, -1.5, 0),)))
    assert img.shape == (60, 108, 3) and img.dtype == np.uint8
    assert 30 < img.mean() < 220 and img.std() > 10  # a lit, structured room, not a blank frame


def test_same_seed_same_pixels_and_other_seed_other_room(renderer):
    snap = Snapshot(camera=CameraState(x=-1.5, y=0.3, z=1.6, yaw=0.1),
                    people=(facing(LOOK, 0, 0, -1.5, 0.3), facing(TALL_CAP, 2.0, 1.0, -1.5, 0.3)))
    other = Renderer(max_people=4, seed=0)
    try:
        renderer.new_session([LOOK, TALL_CAP], np.random.default_rng(7))
        other.new_session([LOOK, TALL_CAP], np.random.default_rng(7))
        a = renderer.render(snap)
        b = other.render(snap)
        assert np.array_equal(a, b)
        assert np.array_equal(a, renderer.render(snap))  # rendering has no hidden state
        other.new_session([LOOK, TALL_CAP], np.random.default_rng(8))
        assert np.abs(other.render(snap).astype(int) - a).mean() > 3  # a new session looks different
    finally:
        other.close()


CASES = [
    # (look, camera, person position, crouch)
    (LOOK, CameraState(x=-1.5, y=0.0, z=1.66, yaw=0.0), (0.0, 0.0), 0.0),
    (LOOK, CameraState(x=-1.0, y=0.2, z=1.4, yaw=0.0), (0.0, 0.0), 0.0),
    (TALL_CAP, CameraState(x=-2.0, y=0.5, z=1.5, yaw=-0.6), (0.0, 0.0), 0.0),
    (SHORT_BAND, CameraState(x=1.0, y=-1.0, z=1.8, yaw=math.pi - 0.3), (-1.2, -0.2), 0.0),
    (LOOK, CameraState(x=-1.2, y=0.0, z=1.5, yaw=-0.3), (0.0, -0.3), 0.7),
    (TALL_CAP, CameraState(x=-4.2, y=0.0, z=1.6, yaw=0.0), (0.0, 0.6), 0.0),
]


@pytest.mark.parametrize("look,cam,pos,crouch", CASES)
def test_head_is_where_project_predicts(renderer, look, cam, pos, crouch):
    renderer.new_session([look], np.random.default_rng(3))
    person = facing(look, pos[0], pos[1], cam.x, cam.y, crouch=crouch)
    snap = Snapshot(camera=cam, people=(person,))
    rel = relative_pose(look, person[1], cam)
    u, v = project(rel[:3])
    assert 10 < u < 98 and 10 < v < 50, "test case must keep the head well inside the image"
    mask = person_mask(renderer, snap, without={0})
    f = focal_length_px()
    # The top of the silhouette is the top of the hair (or the cap): it varies with the person's style.
    _, v_top_pred = project(rel[:3] + np.array([0.0, 0.0, renderer.head_top(look)]))
    r_px = f * 0.1 / rel[0]
    top, u_top = head_top_and_u(mask, u, 1.5 * r_px + 2)
    # Measured errors are below 0.7 px; a 3 cm misplacement at 1.5 m is 1.3 px.
    assert abs(u_top - u) < 1.0
    assert abs(top - v_top_pred) < 1.2


def head_width_px(renderer, dist):
    cam = CameraState(x=-dist, y=0.0, z=float(head_centre(LOOK, PersonState(0, 0, 0, 0))[2]), yaw=0.0)
    snap = Snapshot(camera=cam, people=(facing(LOOK, 0.0, 0.0, -dist, 0.0),))
    mask = person_mask(renderer, snap, without={0})
    u, v = project(relative_pose(LOOK, snap.people[0][1], cam)[:3])
    row = mask[int(v)]
    return int(row.sum()), u, row


def test_projected_size_shrinks_with_distance(renderer):
    renderer.new_session([LOOK], np.random.default_rng(4))
    f = focal_length_px()
    widths = []
    for dist in (1.0, 1.5, 2.5, 4.0):
        w, u, row = head_width_px(renderer, dist)
        # At the centre's row the silhouette is the head (with hair): about 2 x 0.09 m wide.
        expected = 2 * 0.09 * f / dist
        assert abs(w - expected) < 1.5 + 0.2 * expected, (dist, w, expected)
        widths.append(w)
    assert widths == sorted(widths, reverse=True) and widths[0] > 2.5 * widths[-1]


def test_dark_spell_is_much_darker(renderer):
    renderer.new_session([LOOK], np.random.default_rng(5))
    cam = CameraState(x=-1.5, y=0.0, z=1.6, yaw=0.0)
    people = (facing(LOOK, 0, 0, -1.5, 0),)
    lit = renderer.render(Snapshot(camera=cam, people=people, lighting=Lighting()))
    dark = renderer.render(Snapshot(camera=cam, people=people, lighting=Lighting(dark=True)))
    assert dark.mean() < 0.15 * lit.mean()


def test_lights_toggle_and_move(renderer):
    renderer.new_session([LOOK], np.random.default_rng(6))
    cam = CameraState(x=-1.5, y=0.0, z=1.6, yaw=0.0)
    people = (facing(LOOK, 0, 0, -1.5, 0),)
    base = renderer.render(Snapshot(camera=cam, people=people, lighting=Lighting()))
    no_overhead = renderer.render(Snapshot(camera=cam, people=people, lighting=Lighting(overhead_on=(False, False))))
    assert no_overhead.mean() < base.mean() - 10
    moved = Lighting(spot_pos=((-1.0, 2.0, 1.8), (3.0, 3.0, 2.5)), spot_color=((1.0, 0.5, 0.2), (1.0, 1.0, 1.0)))
    warm = renderer.render(Snapshot(camera=cam, people=people, lighting=moved)).astype(int)
    assert np.abs(warm - base).mean() > 2
    assert (warm[..., 0] - warm[..., 2]).mean() > (base[..., 0].astype(int) - base[..., 2]).mean()  # warmer


def test_person_behind_camera_is_not_visible(renderer):
    renderer.new_session([LOOK], np.random.default_rng(9))
    cam = CameraState(x=0.0, y=0.0, z=1.6, yaw=0.0)
    behind = (facing(LOOK, -1.5, 0.0, 0.0, 0.0),)
    assert np.array_equal(renderer.render(Snapshot(camera=cam, people=behind)),
                          renderer.render(Snapshot(camera=cam, people=())))
    # ...and the same person in front is visible (the comparison above can fail).
    ahead = (facing(LOOK, 1.5, 0.0, 0.0, 0.0),)
    assert not np.array_equal(renderer.render(Snapshot(camera=cam, people=ahead)),
                              renderer.render(Snapshot(camera=cam, people=())))


def test_several_people_each_where_predicted(renderer):
    looks = [LOOK, TALL_CAP, SHORT_BAND]
    renderer.new_session(looks, np.random.default_rng(10))
    cam = CameraState(x=-2.0, y=0.0, z=1.6, yaw=0.0)
    people = (facing(LOOK, 0.0, 0.0, -2.0, 0.0), facing(TALL_CAP, 1.5, 1.6, -2.0, 0.0),
              facing(SHORT_BAND, 2.5, -2.2, -2.0, 0.0))
    snap = Snapshot(camera=cam, people=people)
    for k, (look, state) in enumerate(people):
        rel = relative_pose(look, state, cam)
        u, _ = project(rel[:3])
        _, v_top = project(rel[:3] + np.array([0.0, 0.0, renderer.head_top(look)]))
        mask = person_mask(renderer, snap, without={k})
        r_px = focal_length_px() * 0.1 / rel[0]
        top, u_top = head_top_and_u(mask, u, 1.5 * r_px + 2)
        assert abs(u_top - u) < 1.0 and abs(top - v_top) < 1.2, k


def test_headwear_facing_and_tilt_change_only_the_head(renderer):
    cam = CameraState(x=-1.2, y=0.0, z=1.66, yaw=0.0)
    capped = PersonLook(**{**LOOK.__dict__, "headwear": "cap"})
    # The same session draws (room, styles) with and without the cap: only the look differs.
    renderer.new_session([capped], np.random.default_rng(11))
    with_cap = renderer.render(Snapshot(camera=cam, people=(facing(capped, 0, 0, -1.2, 0),))).astype(int)
    renderer.new_session([LOOK], np.random.default_rng(11))
    bare = renderer.render(Snapshot(camera=cam, people=(facing(LOOK, 0, 0, -1.2, 0),))).astype(int)
    back = renderer.render(Snapshot(camera=cam, people=(facing(LOOK, 0, 0, -1.2, 0, turn=math.pi),))).astype(int)
    look, upright = facing(LOOK, 0, 0, -1.2, 0)
    nodding = PersonState(**{**upright.__dict__, "head_pitch": 0.45, "head_roll": 0.15})
    tilted = renderer.render(Snapshot(camera=cam, people=((look, nodding),))).astype(int)
    u, v = project(relative_pose(LOOK, facing(LOOK, 0, 0, -1.2, 0)[1], cam)[:3])
    r_px = focal_length_px() * 0.12 / 1.2
    for other in (with_cap, back, tilted):
        changed = np.abs(other - bare).sum(axis=2) > 24
        ys, xs = np.nonzero(changed)
        assert ys.size > 10  # the cap / the back of the head are visible
        # Everything that changed is on or right around the head.
        assert np.all(np.abs(xs + 0.5 - u) < 2.5 * r_px) and np.all(np.abs(ys + 0.5 - v) < 2.5 * r_px)


def test_people_keep_their_slot_when_others_drop_out(renderer):
    """A bystander who moves up in the snapshot's order keeps their style (their pool slot)."""
    looks = [LOOK, TALL_CAP, SHORT_BAND]
    renderer.new_session(looks, np.random.default_rng(12))
    cam = CameraState(x=-2.0, y=0.0, z=1.6, yaw=0.0)
    target = facing(LOOK, 0.0, 0.0, -2.0, 0.0)
    second = facing(TALL_CAP, 1.5, 1.6, -2.0, 0.0)
    third = facing(SHORT_BAND, 2.0, -1.6, -2.0, 0.0)
    behind = facing(TALL_CAP, -4.0, 0.0, -2.0, 0.0)  # behind the camera: in the snapshot, not in view
    all_three = renderer.render(Snapshot(camera=cam, people=(target, behind, third)))
    two = renderer.render(Snapshot(camera=cam, people=(target, third)))
    assert np.array_equal(all_three, two)  # the third person looks the same at index 2 or 1
    assert not np.array_equal(two, renderer.render(Snapshot(camera=cam, people=(target, second))))


def test_renders_from_another_thread(renderer):
    """The daemon's simulated camera may render from a worker thread (EGL binds contexts to threads)."""
    import threading

    renderer.new_session([LOOK], np.random.default_rng(13))
    snap = Snapshot(camera=CameraState(x=-1.5, y=0.0, z=1.6, yaw=0.0), people=(facing(LOOK, 0, 0, -1.5, 0),))
    here = renderer.render(snap)
    out = {}

    def work():
        try:
            out["image"] = renderer.render(snap)
        except Exception as err:  # reported below, with the error
            out["error"] = err

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert "error" not in out, out.get("error")
    assert np.array_equal(out["image"], here)


SUBPROCESS_RENDER = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from test_render import LOOK, facing
from follower.sim.render import Renderer
from follower.sim.state import CameraState, Snapshot
r = Renderer(max_people=4, seed=0)
r.new_session([LOOK], np.random.default_rng(14))
snap = Snapshot(camera=CameraState(x=-1.3, y=0.2, z=1.6, yaw=0.1), people=(facing(LOOK, 0, 0, -1.3, 0.2),))
np.save(sys.argv[1], r.render(snap))
"""


def test_same_pixels_in_another_process(renderer, tmp_path):
    """Acquisition workers are separate processes: a seed must give the same bytes in any of them."""
    import subprocess
    import sys

    out = tmp_path / "frame.npy"
    code = SUBPROCESS_RENDER.format(tests=os.path.dirname(__file__))
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, timeout=60)
    renderer.new_session([LOOK], np.random.default_rng(14))
    snap = Snapshot(camera=CameraState(x=-1.3, y=0.2, z=1.6, yaw=0.1), people=(facing(LOOK, 0, 0, -1.3, 0.2),))
    assert np.array_equal(np.load(out), renderer.render(snap))


def test_bad_requests_are_refused():
    r = Renderer(max_people=1, seed=0)
    try:
        with pytest.raises(ValueError, match="pool has 1"):
            r.new_session([LOOK, TALL_CAP], np.random.default_rng(0))
        cam = CameraState(x=-1.5, y=0.0, z=1.6, yaw=0.0)
        with pytest.raises(ValueError, match="pool has 1"):
            r.render(Snapshot(camera=cam, people=(facing(LOOK, 0, 0, -1.5, 0), facing(TALL_CAP, 1, 1, -1.5, 0))))
    finally:
        r.close()
    with pytest.raises(ValueError, match="headwear"):
        Renderer(max_people=1).new_session([PersonLook(**{**LOOK.__dict__, "headwear": "helmet"})],
                                           np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="closed"):
        r.render(Snapshot(camera=cam, people=()))


def test_scene_geometry_helpers():
    """Orientation helpers the scene relies on: yaw composition, capsules, wall items facing the room."""
    from follower.sim.scene import WALL_ITEM_QUAT, capsule, quat_mul, quat_yaw

    def rotate(q, v):
        w, x, y, z = q
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        return r @ np.asarray(v, float)

    assert np.allclose(quat_mul(quat_yaw(0.3), quat_yaw(0.5)), quat_yaw(0.8))
    assert np.allclose(rotate(WALL_ITEM_QUAT, (0, 0, 1)), (1, 0, 0))  # plane normal -> into the room
    assert np.allclose(rotate(WALL_ITEM_QUAT, (0, 1, 0)), (0, 0, 1))  # plane's y -> up
    pos, quat, size = capsule((0, 0, 0), (0, 0.4, 0.3), 0.05)
    assert np.allclose(pos, (0, 0.2, 0.15)) and np.isclose(size[1], 0.25)
    assert np.allclose(rotate(quat, (0, 0, 1)), np.array([0, 0.4, 0.3]) / 0.5)


def test_culling_people_out_of_view_changes_no_pixel(renderer):
    """People wholly outside the view are not drawn at all; that must never change a pixel."""
    rng = np.random.default_rng(15)
    looks = [LOOK, TALL_CAP, SHORT_BAND]
    renderer.new_session(looks, np.random.default_rng(16))
    culled = 0
    try:
        for _ in range(40):
            cam = CameraState(x=float(rng.uniform(-2, 2)), y=float(rng.uniform(-2, 2)), z=float(rng.uniform(0.8, 2.2)),
                              yaw=float(rng.uniform(-math.pi, math.pi)))
            people = tuple(
                (look, PersonState(x=cam.x + float(rng.uniform(-2.5, 2.5)), y=cam.y + float(rng.uniform(-2.5, 2.5)),
                                   body_yaw=float(rng.uniform(-3, 3)), head_yaw=float(rng.uniform(-3, 3)),
                                   crouch=float(rng.uniform(0, 1)) * (rng.random() < 0.3)))
                for look in looks
            )
            snap = Snapshot(camera=cam, people=people)
            culled += sum(not renderer._may_be_seen(look, st, cam) for look, st in people)
            renderer.cull = True
            a = renderer.render(snap)
            renderer.cull = False
            b = renderer.render(snap)
            assert np.array_equal(a, b)
    finally:
        renderer.cull = True
    assert culled > 20  # the check above covered many culled people
