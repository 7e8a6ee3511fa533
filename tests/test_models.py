"""M1, M2, M3: the paper's parameter counts, the raw-input interface, and the R² metric."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from follower.learn import metrics, models  # noqa: E402


@pytest.mark.parametrize("kind, expected", [("m1", 1_334_404), ("m2", 1_334_916), ("m3", 35_204)])
def test_parameter_counts_match_the_paper(kind, expected):
    model = models.build(kind)
    assert models.count_parameters(model) == expected == models.PARAMETER_COUNTS[kind]
    # BatchNorm running statistics are part of the count, num_batches_tracked is not
    trainable = sum(p.numel() for p in model.parameters())
    stats = sum(b.numel() for n, b in model.named_buffers() if "running" in n)
    assert trainable + stats == expected


def test_forward_shapes_take_raw_uint8_nhwc_images():
    torch.manual_seed(0)
    images = torch.randint(0, 256, (3, 60, 108, 3), dtype=torch.uint8)
    odom = torch.randn(3, 2)
    pose = torch.randn(3, 4)
    for model, args in ((models.M1(), (images,)), (models.M2(), (images, odom)), (models.M3(), (pose, odom))):
        model.eval()
        with torch.no_grad():
            out = model(*args)
        assert out.shape == (3, 4) and out.dtype == torch.float32
        # batch 1 works too (the tick)
        with torch.no_grad():
            assert model(*(a[:1] for a in args)).shape == (1, 4)


def test_scaling_is_inside_the_model():
    """The model divides by 255 itself: feeding uint8 equals feeding the scaled float NCHW to the backbone."""
    torch.manual_seed(0)
    model = models.M1().eval()
    images = torch.randint(0, 256, (2, 60, 108, 3), dtype=torch.uint8)
    scaled = images.permute(0, 3, 1, 2).float() / 255.0
    with torch.no_grad():
        a = model(images)
        b = model.head(model.backbone(scaled))
    torch.testing.assert_close(a, b)
    assert "255" in models.INPUT_SCALING


def test_m2_uses_odometry_and_m3_uses_both_inputs():
    torch.manual_seed(0)
    images = torch.randint(0, 256, (2, 60, 108, 3), dtype=torch.uint8)
    m2, m3 = models.M2().eval(), models.M3().eval()
    with torch.no_grad():
        assert not torch.allclose(m2(images, torch.zeros(2, 2)), m2(images, torch.ones(2, 2)))
        pose = torch.randn(2, 4)
        assert not torch.allclose(m3(pose, torch.zeros(2, 2)), m3(pose, torch.ones(2, 2)))
        assert not torch.allclose(m3(pose, torch.zeros(2, 2)), m3(pose + 1, torch.zeros(2, 2)))


def test_only_convolution_kernels_are_regularised():
    model = models.M1()
    convs = models.conv_weights(model)
    assert len(convs) == 1 + 2 + 3 + 3  # stem, block1 (identity shortcut), block2/3 with 1x1 shortcuts
    assert all(w.dim() == 4 for w in convs)
    assert models.conv_weights(models.M3()) == []


def test_r2_known_cases():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(200, 4)) * [1.0, 2.0, 0.5, 3.0] + [0.0, 1.0, -2.0, 5.0]
    np.testing.assert_allclose(metrics.r2(y, y), 1.0)
    np.testing.assert_allclose(metrics.r2(y, np.broadcast_to(y.mean(axis=0), y.shape)), 0.0, atol=1e-12)
    np.testing.assert_allclose(metrics.r2(y, y.mean(axis=0)), 0.0, atol=1e-12)  # a constant (4,) prediction
    # hand computation: y = [1, 2, 3, 4], pred = [1, 2, 3, 5] -> ss_res = 1, ss_tot = 5 -> 0.8
    np.testing.assert_allclose(metrics.r2([1, 2, 3, 4], [1, 2, 3, 5]), [0.8])
    np.testing.assert_allclose(metrics.rmse([1, 2, 3, 4], [1, 2, 3, 5]), [0.5])
    # worse than the mean is negative; a constant column has no R²
    assert metrics.r2([1, 2, 3, 4], [4, 3, 2, 1])[0] < 0
    assert np.isnan(metrics.r2([2, 2, 2], [2, 2, 2])[0])
    assert metrics.per_variable(metrics.r2(y, y)) == {"ax": 1.0, "ay": 1.0, "vz": 1.0, "wz": 1.0}


def test_angle_r2_wraps_around():
    rng = np.random.default_rng(1)
    # Faces seen from behind: theta near +-pi, where plain R² takes a tiny miss across the seam for 2 pi.
    theta = np.pi + rng.normal(0.0, 0.3, 500)
    theta = (theta + np.pi) % (2 * np.pi) - np.pi
    pred = theta + rng.normal(0.0, 0.05, 500)  # small errors; some cross the seam
    pred = (pred + np.pi) % (2 * np.pi) - np.pi
    wrapped = metrics.r2_angle(theta, pred)[0]
    assert wrapped > 0.95 and metrics.r2(theta, pred)[0] < 0.9
    # Away from the seam both agree; a constant at the circular mean scores about 0.
    near = rng.normal(0.0, 0.3, 500)
    np.testing.assert_allclose(metrics.r2_angle(near, near + 0.01), metrics.r2(near, near + 0.01), atol=1e-9)
    assert abs(metrics.r2_angle(theta, np.full(500, np.pi))[0]) < 0.05
    pose = np.column_stack([rng.normal(size=(500, 3)), theta])
    est = np.column_stack([pose[:, :3] * 0.9, pred])
    r = metrics.pose_r2(pose, est)
    np.testing.assert_allclose(r[:3], metrics.r2(pose[:, :3], est[:, :3]))
    assert r[3] == wrapped
