import math

import numpy as np
import pytest

from follower.core.types import HOVER, Control, Pose, wrap_angle


@pytest.mark.parametrize(
    "angle, wrapped",
    [(0.0, 0.0), (math.pi, -math.pi), (-math.pi, -math.pi), (3 * math.pi / 2, -math.pi / 2), (-7.0, -7.0 + 2 * math.pi)],
)
def test_wrap_angle_into_half_open_interval(angle, wrapped):
    assert float(wrap_angle(angle)) == pytest.approx(wrapped)


def test_wrap_angle_vectorised_range():
    a = np.linspace(-50, 50, 10001)
    w = wrap_angle(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)


def test_round_trips_and_hover():
    p = Pose(1.0, -0.5, 0.2, 0.1)
    assert Pose.from_array(p.as_array()) == p
    assert p.distance == pytest.approx(math.hypot(1.0, 0.5))
    assert HOVER.is_hover and not Control(0.1, 0, 0, 0).is_hover
    with pytest.raises(ValueError, match="ax_mps2 must be finite"):
        Control(float("nan"), 0, 0, 0)  # refused when built (it was only marked not finite)
    with pytest.raises(ValueError):
        Control.from_array([1, 2, 3])
