"""``make_scene``: one sequence of a seed's room rendered, noised and written in a layout."""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from a2si_core.data.synthetic.atomic import partial_sibling
from a2si_core.data.synthetic.room import Room, make_room
from a2si_core.data.synthetic.photos import photo_paths
from a2si_core.data.synthetic.sensor import (COLOR_NOISE_DN, DEPTH_NOISE, KINECT_V1_BASELINE,
                                             encode_depth, kinect_depth_noise,
                                             structured_light_depth)
from a2si_core.data.synthetic.trajectory import handheld_trajectory
from a2si_core.data.synthetic.writers import LAYOUTS, WRITERS
from a2si_core.geometry import invert_transform, transform_points


@dataclass
class SynthScene:
    """What ``make_scene`` wrote: its raw root, names, intrinsics and ground-truth geometry."""
    root: Path
    layout: str
    scene: str
    sequence: str
    K: np.ndarray
    T_world_from_cam: list[np.ndarray]
    T_room_from_world: np.ndarray        # dataset world -> room frame (for ``room``)
    room: Room
    seconds: float

    def surface_distance(self, points_world: np.ndarray) -> np.ndarray:
        """Distance (m) of dataset-world points to the rendered surfaces (exact geometry)."""
        return self.room.surface_distance(transform_points(self.T_room_from_world, points_world))


def make_scene(out_dir: str | Path, layout: str = "7scenes", seed: int = 0, frames: int = 50,
               scene: str | int | None = None, sequence: int = 1, split: str | None = None,
               noise: bool = True, progress: bool = False, depth_noise: str = "simple",
               photo_textures: str | Path | None = None, photo_frames: str | None = None,
               photo_share: float = 0.5, photo_jitter: float = 1.0) -> SynthScene:
    """Render one sequence of the room of ``seed`` into ``out_dir`` in the ``layout``.

    scene: 7scenes scene folder name (default "synth") or rgbdv2 scene number (default 1,
    i.e. a training scene; 9-10 val, 11-14 test). sequence: 7scenes seq-KK number (other
    sequences of the same seed share the room). split: 7scenes only, "train"/"test" appends
    the sequence to that split file. depth_noise: "simple" or "kinect" (``sensor``; with
    ``noise``). photo_textures: a folder of images or a 7-Scenes root whose photographs
    texture a ``photo_share`` of the surfaces (``photos``; ``photo_frames`` selects 7-Scenes
    frames, ``photo_jitter`` scales the colour jitter). The marker records these options only
    where they are used, so a default render's files are what they were before the options.
    """
    t0 = time.perf_counter()
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout '{layout}', expected one of {LAYOUTS}")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if sequence < 1:
        raise ValueError(f"sequence must be >= 1, got {sequence}")
    if split not in (None, "train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    if depth_noise not in DEPTH_NOISE:
        raise ValueError(f"unknown depth noise '{depth_noise}', expected one of {DEPTH_NOISE}")
    if depth_noise != "simple" and not noise:
        raise ValueError(f"depth noise '{depth_noise}' needs noise; noise=False is exact depth")
    photos = None if photo_textures is None else photo_paths(photo_textures, photo_frames)
    if photos is None and photo_frames is not None:
        raise ValueError("photo frames select the frames of photo textures; none were given")
    out = Path(out_dir)
    writer = WRITERS[layout](out, scene, sequence, split)
    room = make_room(seed, photos, photo_share, photo_jitter)
    poses_room = handheld_trajectory(seed, sequence, frames, room)
    T_room_from_world = writer.room_from_world(poses_room)
    marker = {"layout": layout, "seed": seed, "frames": frames, "scene": writer.scene,
              "sequence": sequence, "split": split, "noise": noise}
    if depth_noise != "simple":
        marker["depth_noise"] = depth_noise
    if photos is not None:
        marker.update(photo_textures=str(photo_textures), photo_frames=photo_frames,
                      photo_share=photo_share, photo_jitter=photo_jitter,
                      photo_count=len(photos))
    T_world_from_room = invert_transform(T_room_from_world)
    poses_world = [T_world_from_room @ T for T in poses_room]
    noise_rng = np.random.default_rng([seed, sequence, 0xD0153])
    gain = 1.0 + 0.04 * np.sin(np.arange(frames) / 37.0 + seed % 11)
    # Rendered beside the final folder and renamed at the end: a kill mid-render leaves only a
    # hidden partial folder, never a sequence with missing frames or default intrinsics. The
    # rename also replaces a previous run's folder whole, so no frame of a longer run survives.
    work = partial_sibling(writer.folder)
    try:
        for i in tqdm(range(frames), desc=f"a2si-synth {layout}", disable=not progress):
            color, depth, cos_inc = room.render(poses_room[i], writer.K)
            if noise and depth_noise == "kinect":
                shadow = room.projector_shadow(poses_room[i], writer.K, depth,
                                               KINECT_V1_BASELINE)
                depth = structured_light_depth(depth, cos_inc, noise_rng, writer.K[0, 0],
                                               shadow)
            elif noise:
                depth = kinect_depth_noise(depth, cos_inc, noise_rng)
            if noise:
                color = (color * gain[i] * 255.0
                         + noise_rng.normal(size=color.shape) * COLOR_NOISE_DN)
            else:
                color = color * 255.0
            rgb = np.clip(np.round(color), 0, 255).astype(np.uint8)
            writer.write_frame(work, i, rgb, encode_depth(depth, writer.depth_scale),
                               poses_world[i])
        writer.finish(work, marker, room, T_world_from_room, seed)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return SynthScene(out, layout, writer.scene, writer.sequence, writer.K, poses_world,
                      T_room_from_world, room, time.perf_counter() - t0)
