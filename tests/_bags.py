"""Helpers for the bags tests: a tiny procedurally generated RGB-D sequence written in the raw
7-Scenes layout (so the converter goes through the real readers and fragment fusion)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from a2si_core.geometry import make_transform
from _ros import next_domain

TINY_K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
TINY_SIZE = (120, 160)        # H, W


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def tiny_pose(i: int) -> np.ndarray:
    """Camera i slides along x and pans slowly, facing a wall about 2 m ahead."""
    return make_transform(_rot_y(0.004 * i), [0.01 * i, 0.02 * np.sin(0.1 * i), 0.0])


def write_tiny_7scenes(root: Path, num_frames: int = 50, scene: str = "tinyroom",
                       seq: str = "seq-01") -> Path:
    """``root/scene/seq/frame-XXXXXX.{color.png,depth.png,pose.txt}`` + the camera files.

    The wall z_world = 2 + 0.15 sin(4 x) cos(3 y) is ray-cast exactly enough for fusion tests
    (fixed-point iteration along each ray); its colour is a texture of the world coordinates.
    """
    seq_dir = root / scene / seq
    seq_dir.mkdir(parents=True, exist_ok=True)
    np.savetxt(root / scene / "camera-intrinsics.txt", TINY_K)
    # one camera renders colour and depth (no Kinect depth-to-colour registration)
    np.savetxt(root / scene / "color-intrinsics.txt", TINY_K)
    np.savetxt(root / scene / "depth-to-color.txt", np.eye(4))
    h, w = TINY_SIZE
    vs, us = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(us - TINY_K[0, 2]) / TINY_K[0, 0], (vs - TINY_K[1, 2]) / TINY_K[1, 1],
                     np.ones_like(us)], axis=-1)
    for i in range(num_frames):
        T = tiny_pose(i)
        R, t = T[:3, :3], T[:3, 3]
        d = rays @ R.T                       # world ray directions (z component ~1)
        s = np.full((h, w), 2.0)
        for _ in range(8):                   # solve t_z + s d_z = wall(x(s), y(s))
            X = t[0] + s * d[..., 0]
            Y = t[1] + s * d[..., 1]
            s = (2.0 + 0.15 * np.sin(4 * X) * np.cos(3 * Y) - t[2]) / d[..., 2]
        X, Y = t[0] + s * d[..., 0], t[1] + s * d[..., 1]
        depth_m = s                          # camera z = s since rays have unit z
        depth = np.round(depth_m * 1000.0).astype(np.uint16)
        depth[:4, :4] = 0                    # a few invalid pixels, as real sensors have
        rgb = np.stack([127 + 120 * np.sin(9 * X), 127 + 120 * np.cos(7 * Y),
                        127 + 120 * np.sin(5 * (X + Y))], axis=-1).astype(np.uint8)
        stem = seq_dir / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(f"{stem}.depth.png", depth)
        np.savetxt(f"{stem}.pose.txt", T)
    return root / scene


REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def ros_env(monkeypatch, tmp_path):
    """Loopback-only discovery, a fresh domain id per test (tests/_ros.py), logs in tmp, the
    project's DDS profile: a2si_ros.environment, the one helper."""
    from a2si_ros.environment import ros_environment
    for key, value in ros_environment({}, domain_id=next_domain(),
                                      log_dir=tmp_path / "roslog").items():
        monkeypatch.setenv(key, value)


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory) -> Path:
    """5 images (every 10th of 50 frames, 1/3 s of bag time apart), each with its 25-frame
    fragment (~9k points)."""
    from bags import convert

    root = tmp_path_factory.mktemp("tiny")
    write_tiny_7scenes(root, num_frames=50)
    out = tmp_path_factory.mktemp("bag") / "tiny"
    convert.convert("7scenes", root, out, clouds="fragments", stride=10, progress=False)
    return out


@pytest.fixture(scope="module")
def tiny_map_bag(tmp_path_factory) -> Path:
    """The tiny room's 5 images against one latched map (map mode)."""
    from bags import convert

    root = tmp_path_factory.mktemp("tinymap")
    write_tiny_7scenes(root, num_frames=50)
    out = tmp_path_factory.mktemp("mapbag") / "tinymap"
    convert.convert("7scenes", root, out, clouds="map", stride=10, progress=False)
    return out
