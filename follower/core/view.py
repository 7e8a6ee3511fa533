"""Whether M1 sees the head, and how A1 turns when it does not.

An M1 may have a second output, `view`: for each frame the probabilities that the head is in the
camera's view, out of it to the left, or out of it to the right (VIEW_FIELDS; "out" means its bearing
is beyond half the horizontal field of view, follower.learn.view). Where the head is out of view M1's
pose is a guess, and a poor one: it reads the heads just outside the view as well inside it, so
controller C turns too slowly, and on the wrong side now and then. Those frames are a few percent of
the data and carry most of A1's yaw-rate error (docs/learning.md). What a head out of view asks for
is plain, though: turn towards it, about as fast as C turns for such heads (the view head's
`turn_rate`, the mean of C's |wz| over out-of-view training frames), and trust M1's range less.

Which side it is on, one frame rarely tells (the view head gets it right for three heads in four):
a head that left the view left it on the side where it was last seen. `LastSeenSide` remembers that
side from the frames where M1 saw the head clearly and off the axis; only before any such frame does
the view head's own left-right guess decide.
"""

from __future__ import annotations

import numpy as np

VIEW_FIELDS = ("in_view", "out_left", "out_right")


def mirror_view(view: np.ndarray) -> np.ndarray:
    """View probabilities (..., 3) as the left-right mirrored frame has them: left and right swap."""
    return np.asarray(view)[..., [0, 2, 1]]


class LastSeenSide:
    """The side (+1 left, -1 right) where the head was last seen clearly: M1 at least `confidence` sure
    it is in view, its estimated bearing at least `bearing_deg` off the camera's axis (nearer the axis
    the sign says little about where the head will leave). A small state machine, fed frames in order."""

    def __init__(self, confidence: float, bearing_deg: float):
        self.confidence = float(confidence)
        self.bearing_deg = float(bearing_deg)
        self.side = 0.0  # 0: not seen since the last reset

    def reset(self) -> None:
        self.side = 0.0

    def update(self, view: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Frames (N, 3) view and (N, 4) pose, in time order: for each, the side a head out of view is
        on (the last clear sighting up to that frame, else the view head's guess); remembers the last."""
        view, pose = np.asarray(view, np.float64), np.asarray(pose, np.float64)
        bearing = np.arctan2(pose[:, 1], pose[:, 0])
        seen = (view[:, 0] >= self.confidence) & (np.abs(bearing) >= np.radians(self.bearing_deg))
        last = np.maximum.accumulate(np.where(seen, np.arange(len(seen)), -1))  # latest sighting so far
        side = np.where(last >= 0, np.sign(bearing[np.maximum(last, 0)]), self.side)
        if len(side):
            self.side = float(side[-1])
        return np.where(side != 0, side, np.sign(view[:, 1] - view[:, 2]))


def toward_unseen_head(control: np.ndarray, view: np.ndarray, side: np.ndarray, *, rate: float,
                       ax_scale: float = 1.0) -> np.ndarray:
    """Controller C's commands (..., 4), blended by the probability p that the head is in view
    (view[..., 0]): C's own where it is; where it is not, the yaw rate `rate` (rad/s) towards `side`
    (+1 left, -1 right) and C's forward acceleration times `ax_scale`.

    The blend is the expected command under M1's probability: it minimises the squared error where
    M1 is unsure (a head at the edge of the image), and a confident M1 gets one command or the other.
    ax: out of view, M1's range is a guess (it reads those heads farther than they are), so A1
    closes or opens the distance less on it (`ax_scale`, chosen on held-out users, follower.learn.view).
    The climb rate and the lateral acceleration stay C's."""
    view = np.asarray(view, dtype=np.float64)
    if view.shape[-1:] != (len(VIEW_FIELDS),):
        raise ValueError(f"view must have shape (..., {len(VIEW_FIELDS)}), got {view.shape}")
    p = view[..., 0]
    out = np.array(control, dtype=np.float64, copy=True)
    out[..., 0] *= p + (1 - p) * ax_scale
    out[..., 3] = p * out[..., 3] + (1 - p) * np.asarray(side, np.float64) * rate
    return out
