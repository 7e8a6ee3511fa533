"""The paper's three networks (Mantegazza et al., ICRA 2019), in PyTorch.

M1  image -> pose (x, y, z, theta)              pre-activation ResNet-8 backbone + dense 256, 128, 4
    (pose_head "cartesian", the paper's; or "polar": the 4 outputs are range, bearing, z, theta, turned
    into x, y, z, theta inside the model; same parameters, see POSE_HEADS)
M2  image, odometry (vx, vy) -> control          same backbone; (vx, vy) joins the pooled features
M3  pose, odometry -> control (ax, ay, vz, wz)   MLP 6 -> 256 -> 128 -> 4

Backbone (as the authors' Keras code): conv 7x7/2, 64 + BN + ReLU, max-pool 3x3/2; three residual blocks
of 64 (stride 1, identity shortcut, no pre-activation since the stem's BN-ReLU precedes it), 128 and 256
(stride 2, 1x1 convolution shortcut), each BN-ReLU-conv3x3-BN-ReLU-conv3x3; final BN-ReLU, global average
pool. Convolutions have biases. Parameter counts including BatchNorm running statistics:
M1 1,334,404; M2 1,334,916; M3 35,204.

The runtime feeds raw data, so the input scaling lives inside the models (and so inside the exported
ONNX graphs): images enter as uint8 RGB NHWC (N, 60, 108, 3) and are turned into float32 NCHW in [0, 1]
(`x = image / 255`; the permuted view is channels-last in memory, which is what oneDNN prefers). Poses and
odometry enter in SI units, unscaled; outputs are in SI units. `INPUT_SCALING` is the sentence written
into policy manifests.
"""

from __future__ import annotations

import torch
from torch import nn


INPUT_SCALING = (
    "image: uint8 RGB NHWC, converted inside the graph to float32 NCHW and divided by 255 (range [0, 1]), "
    "no mean subtraction; odom (vx, vy) m/s and pose (x, y, z, theta) m/rad enter unscaled; outputs are SI units"
)

# Exact parameter counts of the paper's models (with BatchNorm running statistics).
PARAMETER_COUNTS = {"m1": 1_334_404, "m2": 1_334_916, "m3": 35_204}

# The input and output names and shapes of each role: follower.policy.manifest.ROLE_IO.


def image_to_tensor(image: torch.Tensor) -> torch.Tensor:
    """uint8 NHWC -> float32 NCHW / 255 (a permuted view: channels-last memory, no copy before the cast)."""
    return image.permute(0, 3, 1, 2).to(torch.float32) * (1.0 / 255.0)


class PreActBlock(nn.Module):
    """BN-ReLU-conv3x3(stride)-BN-ReLU-conv3x3, plus a shortcut (1x1 conv when the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int, *, preact: bool = True):
        super().__init__()
        self.bn1 = nn.BatchNorm2d(cin) if preact else None
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.bn2 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.shortcut = nn.Conv2d(cin, cout, 1, stride=stride) if (stride != 1 or cin != cout) else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = torch.relu(self.bn1(x)) if self.bn1 is not None else x
        out = self.conv1(a)
        out = self.conv2(torch.relu(self.bn2(out)))
        # Keras ResNet-8 (DroNet-style) takes the shortcut from the block input, not the activation.
        short = self.shortcut(x) if self.shortcut is not None else x
        return out + short


class Backbone(nn.Module):
    """Pre-activation ResNet-8: (N, 3, 60, 108) float -> (N, 256) pooled features."""

    features = 256

    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(3, 64, 7, stride=2, padding=3)
        self.stem_bn = nn.BatchNorm2d(64)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        self.block1 = PreActBlock(64, 64, 1, preact=False)
        self.block2 = PreActBlock(64, 128, 2)
        self.block3 = PreActBlock(128, 256, 2)
        self.final_bn = nn.BatchNorm2d(256)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool(torch.relu(self.stem_bn(self.stem(x))))
        x = self.block3(self.block2(self.block1(x)))
        x = torch.relu(self.final_bn(x))
        return x.mean(dim=(2, 3))


def _head(cin: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU(), nn.Linear(128, 4))


# How M1's four outputs encode the pose. "cartesian" (the paper): x, y, z, theta directly. "polar":
# range sqrt(x^2 + y^2), bearing atan2(y, x), z and theta; forward() returns x, y, z and theta wrapped to
# [-pi, pi), so the exported graph's output means the same either way. The bearing is what the image
# shows directly (the head's column); in x, y it is tangled with the range, the hardest thing to see.
POSE_HEADS = ("cartesian", "polar")


def wrap(angle: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return angle - (2 * torch.pi) * torch.floor((angle + torch.pi) / (2 * torch.pi))


def to_polar(pose: torch.Tensor) -> torch.Tensor:
    """(x, y, z, theta) -> (range, bearing, z, theta)."""
    x, y, z, theta = pose.unbind(-1)
    return torch.stack([torch.hypot(x, y), torch.atan2(y, x), z, theta], dim=-1)


def from_polar(raw: torch.Tensor) -> torch.Tensor:
    """(range, bearing, z, theta) -> (x, y, z, theta wrapped to [-pi, pi))."""
    rng, bearing, z, theta = raw.float().unbind(-1)
    return torch.stack([rng * torch.cos(bearing), rng * torch.sin(bearing), z, wrap(theta)], dim=-1)


class M1(nn.Module):
    """image (N, 60, 108, 3) uint8 RGB -> pose (N, 4) = (x, y, z, theta)."""

    kind = "m1"
    input_names = ("image",)
    output_name = "pose"

    def __init__(self, pose_head: str = "cartesian"):
        super().__init__()
        if pose_head not in POSE_HEADS:
            raise ValueError(f"pose_head must be one of {POSE_HEADS}, got {pose_head!r}")
        self.pose_head = pose_head
        self.backbone = Backbone()
        self.head = _head(Backbone.features)

    def raw(self, image: torch.Tensor) -> torch.Tensor:
        """The head's four outputs, in the pose head's encoding (what the loss compares)."""
        return self.head(self.backbone(image_to_tensor(image)))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        out = self.raw(image)
        return out if self.pose_head == "cartesian" else from_polar(out)


class M2(nn.Module):
    """image (N, 60, 108, 3) uint8 RGB, odom (N, 2) = (vx, vy) -> control (N, 4) = (ax, ay, vz, wz)."""

    kind = "m2"
    input_names = ("image", "odom")
    output_name = "control"

    def __init__(self):
        super().__init__()
        self.backbone = Backbone()
        self.head = _head(Backbone.features + 2)

    def forward(self, image: torch.Tensor, odom: torch.Tensor) -> torch.Tensor:
        features = self.backbone(image_to_tensor(image))
        return self.head(torch.cat([features, odom.to(features.dtype)], dim=1))


class M3(nn.Module):
    """pose (N, 4), odom (N, 2) -> control (N, 4); concatenated inside as (x, y, z, theta, vx, vy)."""

    kind = "m3"
    input_names = ("pose", "odom")
    output_name = "control"

    def __init__(self):
        super().__init__()
        self.head = _head(6)

    def forward(self, pose: torch.Tensor, odom: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([pose, odom], dim=1))


MODELS = {"m1": M1, "m2": M2, "m3": M3}


def build(kind: str, pose_head: str = "cartesian") -> nn.Module:
    """A fresh model; `pose_head` is M1's output encoding (POSE_HEADS), "cartesian" for the others."""
    if kind not in MODELS:
        raise ValueError(f"unknown model {kind!r}: expected one of {sorted(MODELS)}")
    if kind == "m1":
        return M1(pose_head)
    if pose_head != "cartesian":
        raise ValueError(f"pose_head applies to m1 only, got {pose_head!r} for {kind}")
    return MODELS[kind]()


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters plus BatchNorm running mean and variance (not num_batches_tracked)."""
    params = sum(p.numel() for p in model.parameters())
    stats = sum(b.numel() for name, b in model.named_buffers() if not name.endswith("num_batches_tracked"))
    return params + stats


def conv_weights(model: nn.Module) -> list[nn.Parameter]:
    """The convolution kernels: the only tensors the paper regularises (L2 1e-4)."""
    return [m.weight for m in model.modules() if isinstance(m, nn.Conv2d)]
