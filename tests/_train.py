"""Helpers of the training tests: tiny in-memory synthetic pairs and a tiny model config."""
from __future__ import annotations

import numpy as np

from a2si_core.data.prepare import PairSample
from a2si_core.data.synthetic import handheld_trajectory, make_room
from a2si_core.geometry import backproject_depth, invert_transform, transform_points

# 96x128 input: the live preset's 12x16 / 6x8 patch grids on a 1/8 coarse map of 12x16.
TINY_OVERRIDES = ["image_size=96,128", "point.max_points=1500"]
TINY_SIZE = (120, 160)       # rendered image (H, W)


def synthetic_pairs(count: int = 2, seed: int = 0, frames: int = 40, fuse: int = 3,
                    colors: bool = False):
    """``count`` PairSamples of one procedural room, rendered at 160x120.

    The cloud of pair i is the depth of ``fuse`` frames around frame ``i * step + 2`` fused into
    that middle frame; its image is a frame two steps earlier, so the GT is not the identity.
    ``colors``: each cloud point gets its pixel's rendered RGB (``PairSample.colors``).
    """
    room = make_room(seed)
    poses = handheld_trajectory(seed, 1, frames, room)
    h, w = TINY_SIZE
    K = np.array([[146.25, 0.0, 80.0], [0.0, 146.25, 60.0], [0.0, 0.0, 1.0]])
    cache = {}

    def view(i):
        if i not in cache:
            rgb, depth, _ = room.render(poses[i], K, width=w, height=h)
            cache[i] = ((np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth.astype(np.float32))
        return cache[i]

    out = []
    step = max(1, (frames - fuse - 4) // max(count, 1))
    for k in range(count):
        anchor = 4 + k * step
        T_room_from_anchor = poses[anchor]
        parts, rgb = [], []
        for j in range(anchor - fuse // 2, anchor + fuse // 2 + 1):
            pts, uv = backproject_depth(view(j)[1], K, stride=2)
            parts.append(transform_points(invert_transform(T_room_from_anchor) @ poses[j], pts))
            rgb.append(view(j)[0][uv[:, 1], uv[:, 0]])
        cloud = np.concatenate(parts).astype(np.float32)
        img_idx = anchor - 2
        image, depth = view(img_idx)
        T = invert_transform(poses[img_idx]) @ T_room_from_anchor
        out.append(PairSample(scene="synth", name=f"pair{k}", image=image, depth=depth, K=K,
                              points=cloud, T_cam_from_cloud=T, overlap=1.0, seq="seq-01",
                              image_index=img_idx,
                              colors=np.concatenate(rgb) if colors else None))
    return out
