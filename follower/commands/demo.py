"""`follower demo`: fly controller C in a scripted closed loop and print what it does.

A scripted user walks, turns on the spot and turns away; the drone is a double integrator (its
acceleration is the fenced command, rotated by its yaw) that sees the user's true head pose. This
shows the controller and the fence working together; the daemon issue replaces it with the full
simulated flight through the policy runtime.
"""

from __future__ import annotations

import json
import math

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("demo", help="fly the simulated demo and print a summary")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of simulated flight")
    p.add_argument("--rate", type=float, default=30.0, help="control rate, Hz")
    p.set_defaults(handler=run)


def user_head(t: float) -> tuple[np.ndarray, float]:
    """World head position and head yaw of the scripted user at time t."""
    # Walk a slow ellipse, pause to turn on the spot, look around.
    phase = 0.25 * t
    position = np.array([0.6 * math.cos(phase), 0.9 * math.sin(phase), 1.70])
    walking_yaw = phase + math.pi / 2
    yaw = walking_yaw + 0.8 * math.sin(0.4 * t) + (math.pi / 2 if 12.0 < t % 24.0 < 16.0 else 0.0)
    return position, yaw


def relative_pose(head: np.ndarray, head_yaw: float, drone: np.ndarray, drone_yaw: float) -> np.ndarray:
    """Head pose (x, y, z, theta) in the drone's yaw frame."""
    from follower.core.types import wrap_angle

    d = head - drone
    c, s = math.cos(drone_yaw), math.sin(drone_yaw)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2], float(wrap_angle(head_yaw - drone_yaw - math.pi))])


def run(args) -> int:
    from follower.core.controller import control
    from follower.core.fence import Fence, clamp

    fence = Fence()
    dt = 1.0 / args.rate
    position = np.array([-1.5, 0.0, 1.2])
    velocity = np.zeros(3)
    yaw = 0.0
    steps = int(args.duration * args.rate)
    distance_errors, angle_errors = [], []
    print(f"{'t':>5} {'dist':>5} {'theta':>6} {'ax':>6} {'ay':>6} {'vz':>6} {'wz':>6}")
    for k in range(steps):
        t = k * dt
        head, head_yaw = user_head(t)
        pose = relative_pose(head, head_yaw, position, yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        v_body = np.array([c * velocity[0] + s * velocity[1], -s * velocity[0] + c * velocity[1]])
        u = clamp(control(pose, v_body), position, velocity, yaw, fence)
        a_world = np.array([c * u[0] - s * u[1], s * u[0] + c * u[1]])
        velocity[:2] += a_world * dt
        velocity[2] = u[2]
        position += velocity * dt
        yaw = yaw + u[3] * dt
        distance_errors.append(abs(math.hypot(pose[0], pose[1]) - 1.5))
        angle_errors.append(abs(math.atan2(pose[1], pose[0])))
        if k % int(args.rate) == 0:
            print(f"{t:5.1f} {math.hypot(pose[0], pose[1]):5.2f} {pose[3]:6.2f} " + " ".join(f"{x:6.2f}" for x in u))
    summary = {
        "ticks": steps,
        "distance_error_median": float(np.median(distance_errors)),
        "angle_error_median": float(np.median(angle_errors)),
    }
    print(json.dumps(summary))
    return 0
