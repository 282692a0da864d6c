"""The hand-held camera path of ``a2si-synth``: slow orbit, wandering gaze, small tremor."""
from __future__ import annotations

import numpy as np

from a2si_core.data.synthetic.room import Room
from a2si_core import geometry
from a2si_core.geometry import make_transform


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_room_from_cam of an OpenCV camera at ``position`` looking at ``target`` (room z up),
    turned by ``roll`` (rad) about its axis."""
    T = geometry.look_at(position, target, [0.0, 0.0, 1.0])
    x, y, z = T[:3, :3].T
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return make_transform(np.stack([x, y, z], 1), position)


def handheld_trajectory(seed: int, sequence: int, frames: int, room: Room) -> list[np.ndarray]:
    """Smooth T_room_from_cam per frame: slow orbit near the room centre, gaze wandering over
    the furniture and walls, and a small tremor (sums of low-frequency sinusoids)."""
    rng = np.random.default_rng([seed, sequence, 0x7A5])
    t = np.arange(frames, dtype=np.float64)

    def wander(amp, periods):
        out = np.zeros(frames)
        for p in periods:
            out += amp * np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi)) / len(periods)
        return out

    direction = rng.choice([-1.0, 1.0])
    theta = rng.uniform(0, 2 * np.pi) + direction * 2 * np.pi * t / rng.uniform(700, 1000)
    radius = rng.uniform(0.4, 0.75) + wander(0.25, (310, 170))
    height = rng.uniform(1.25, 1.55) + wander(0.12, (260, 90))
    gaze = theta + wander(0.5, (420, 150, 77))
    gaze_r = rng.uniform(1.8, 2.4)
    gaze_z = rng.uniform(0.6, 1.0) + wander(0.35, (230, 110))
    tremor = np.stack([wander(0.006, (23, 11, 7)) for _ in range(3)], 1)
    roll = wander(0.05, (190, 61))
    poses = []
    for i in range(frames):
        pos = np.array([radius[i] * np.cos(theta[i]), radius[i] * np.sin(theta[i]), height[i]])
        pos += tremor[i]
        target = np.array([pos[0] + gaze_r * np.cos(gaze[i]), pos[1] + gaze_r * np.sin(gaze[i]),
                           gaze_z[i]])
        poses.append(look_at(pos, target, roll[i]))
    return poses
