"""The two raw layouts ``a2si-synth`` writes, one writer each (exactly what
``a2si_core.data.readers`` reads):

- 7scenes: DIR/<scene>/seq-KK/frame-XXXXXX.{color.png,depth.png (mm),pose.txt}; with
  ``split`` the sequence is appended to DIR/<scene>/TrainSplit.txt or TestSplit.txt.
- rgbdv2: DIR/imgs/scene_NN/XXXXX-{color,depth}.png (0.1 mm), DIR/pc/NN.pose
  ("qw qx qy qz tx ty tz", world = first camera, as the real files) and DIR/pc/NN.ply (the
  room's surface, coloured, 2.5 cm voxels, in that world frame).

A writer says where the sequence goes (``folder``), with which intrinsics and depth unit, and
in which world frame; ``make_scene`` renders the frames into a partial folder through
``write_frame`` and hands it to ``finish``, which puts it in place with its marker last.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from a2si_core.data.readers import (RGBDV2_DEPTH_SCALE, RGBDV2_K, SEVEN_SCENES_DEPTH_SCALE,
                                    SEVEN_SCENES_K)
from a2si_core.data.synthetic.atomic import (COMPLETE_MARKER, RGBDV2_MARKER_SUFFIX,
                                             replace_dir, write_atomic)
from a2si_core.data.synthetic.room import Room
from a2si_core.geometry import quaternion_from_rotation


def _matrix_text(M: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.10g}" for v in row) + "\n" for row in np.asarray(M))


class SevenScenesWriter:
    """One 7-Scenes sequence: DIR/<scene>/seq-KK, world = room frame."""

    def __init__(self, out: Path, scene: str | int | None, sequence: int, split: str | None):
        self.out = Path(out)
        self.K, self.depth_scale = SEVEN_SCENES_K.copy(), SEVEN_SCENES_DEPTH_SCALE
        self.scene = "synth" if scene is None else str(scene)
        self.sequence_number = sequence
        self.sequence = f"seq-{sequence:02d}"
        self.split = split
        self.folder = self.out / self.scene / self.sequence

    def room_from_world(self, poses_room: list[np.ndarray]) -> np.ndarray:
        """T_room_from_world of the dataset's world frame: the room frame itself."""
        return np.eye(4)

    def write_frame(self, work: Path, i: int, rgb: np.ndarray, raw_depth: np.ndarray,
                    T_world_from_cam: np.ndarray) -> None:
        """Frame ``i``'s colour, depth and pose files into the partial folder ``work``."""
        stem = work / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(f"{stem}.depth.png", raw_depth)
        np.savetxt(f"{stem}.pose.txt", T_world_from_cam, fmt="%.18e")

    def finish(self, work: Path, marker: dict, room: Room, T_world_from_room: np.ndarray,
               seed: int) -> None:
        """The scene's calibration files, the marker inside ``work``, ``work`` renamed into
        place, then the split file."""
        # One camera renders colour and depth: say so, or the reader would register the
        # depth as if it came from the Kinect's separate depth camera. Written before the
        # sequence appears, so no visible sequence ever has the 7-Scenes default K.
        scene_dir = self.out / self.scene
        write_atomic(scene_dir / "camera-intrinsics.txt", _matrix_text(self.K))
        write_atomic(scene_dir / "color-intrinsics.txt", _matrix_text(self.K))
        write_atomic(scene_dir / "depth-to-color.txt", _matrix_text(np.eye(4)))
        write_atomic(work / COMPLETE_MARKER, json.dumps(marker, sort_keys=True) + "\n")
        replace_dir(work, self.folder)
        if self.split is not None:
            name = "TrainSplit.txt" if self.split == "train" else "TestSplit.txt"
            split_file = scene_dir / name
            lines = split_file.read_text().split() if split_file.is_file() else []
            entry = f"sequence{self.sequence_number}"
            if entry not in lines:
                write_atomic(split_file, "\n".join(lines + [entry]) + "\n")


class RGBDV2Writer:
    """One RGB-D Scenes v2 scene: DIR/imgs/scene_NN + DIR/pc/NN.{pose,ply}, world = first
    camera."""

    def __init__(self, out: Path, scene: str | int | None, sequence: int, split: str | None):
        if split is not None:
            raise ValueError("rgbdv2 splits follow the scene number; do not pass split")
        self.out = Path(out)
        self.K, self.depth_scale = RGBDV2_K.copy(), RGBDV2_DEPTH_SCALE
        self.number = 1 if scene is None else int(scene)
        if not 1 <= self.number <= 99:
            raise ValueError(f"rgbdv2 scene number must be in 1..99, got {self.number}")
        self.scene = self.sequence = f"scene_{self.number:02d}"
        self.folder = self.out / "imgs" / self.scene
        self._pose_lines: list[str] = []

    def room_from_world(self, poses_room: list[np.ndarray]) -> np.ndarray:
        """T_room_from_world of the dataset's world frame: the first camera, as the real poses."""
        return poses_room[0].copy()

    def write_frame(self, work: Path, i: int, rgb: np.ndarray, raw_depth: np.ndarray,
                    T_world_from_cam: np.ndarray) -> None:
        """Frame ``i``'s colour and depth images into ``work``; its pose line is kept for
        ``finish``."""
        cv2.imwrite(str(work / f"{i:05d}-color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(work / f"{i:05d}-depth.png"), raw_depth)
        q = quaternion_from_rotation(T_world_from_cam[:3, :3])
        self._pose_lines.append(" ".join(f"{v:.12g}" for v in (*q, *T_world_from_cam[:3, 3])))

    def finish(self, work: Path, marker: dict, room: Room, T_world_from_room: np.ndarray,
               seed: int) -> None:
        """The images renamed into place, then the poses, the room's cloud and the marker."""
        # The scene's files live in two folders: the old marker goes first, the new one is
        # written after the images are in place and the poses and cloud are complete.
        pc_dir = self.out / "pc"
        pc_dir.mkdir(parents=True, exist_ok=True)
        done = pc_dir / f"{self.number:02d}{RGBDV2_MARKER_SUFFIX}"
        done.unlink(missing_ok=True)
        replace_dir(work, self.folder)
        write_atomic(pc_dir / f"{self.number:02d}.pose", "\n".join(self._pose_lines) + "\n")
        cloud = room.sample_cloud(seed=seed)
        cloud.transform(T_world_from_room)
        ply = pc_dir / f".{self.number:02d}.partial-{os.getpid()}.ply"   # open3d needs .ply
        try:
            if not o3d.io.write_point_cloud(str(ply), cloud):
                raise OSError(f"open3d could not write {ply}")
            os.replace(ply, pc_dir / f"{self.number:02d}.ply")
        finally:
            ply.unlink(missing_ok=True)
        write_atomic(done, json.dumps(marker, sort_keys=True) + "\n")


WRITERS = {"7scenes": SevenScenesWriter, "rgbdv2": RGBDV2Writer}
LAYOUTS = tuple(WRITERS)
