"""The one resize from a camera frame to a policy input (follower.video.preprocess)."""

import cv2
import numpy as np
import pytest

from follower.core.types import IMAGE_SHAPE
from follower.video.preprocess import preprocess

ROWS, COLS, _ = IMAGE_SHAPE


def opencv_area(frame: np.ndarray) -> np.ndarray:
    return cv2.resize(frame, (COLS, ROWS), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("height, width", [(480, 640), (480, 856), (720, 1280), (240, 320), (120, 108),
                                           (500, 640), (480, 100), (61, 108)])
def test_the_resize_is_opencvs_area_resize_to_within_one_level(height, width):
    # Row-divisible shrinks take the fast path; the others (500 rows, a stretch, 61 rows) OpenCV's own.
    frame = np.random.default_rng(height * width).integers(0, 256, (height, width, 3), dtype=np.uint8)
    diff = np.abs(preprocess(frame, color="rgb").astype(int) - opencv_area(frame))
    assert diff.max() <= 1
    assert (diff > 0).mean() < 0.001


def test_a_uniform_frame_stays_uniform_and_colours_come_out_rgb():
    frame = np.empty((480, 640, 3), np.uint8)
    frame[:] = (10, 128, 250)  # BGR
    out = preprocess(frame)
    assert out.shape == IMAGE_SHAPE and out.dtype == np.uint8 and out.flags.c_contiguous
    assert (out == (250, 128, 10)).all()
    assert (preprocess(frame, color="rgb") == (10, 128, 250)).all()


def test_a_left_right_split_lands_in_the_right_columns():
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[:, 320:] = 255
    out = preprocess(frame)[:, :, 0].astype(int)
    assert (out[:, :53] == 0).all() and (out[:, 55:] == 255).all()  # 320 px is column 54 of 108


def test_bad_frames_and_options_are_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((480, 640, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        preprocess(np.zeros((480, 640), np.uint8))
    with pytest.raises(ValueError, match="color"):
        preprocess(np.zeros((480, 640, 3), np.uint8), color="yuv")
    with pytest.raises(ValueError, match="resize"):
        preprocess(np.zeros((480, 640, 3), np.uint8), resize="cubic")
