"""Readers for the raw 7-Scenes and RGB-D Scenes v2 layouts (any frame range, partial sequences).

7-Scenes (Microsoft, as downloaded and unzipped)::

    <root>/<scene>/seq-XX/frame-XXXXXX.color.png|jpg   colour, 640x480
    <root>/<scene>/seq-XX/frame-XXXXXX.depth.png       uint16 millimetres, 0 and 65535 invalid
    <root>/<scene>/seq-XX/frame-XXXXXX.pose.txt        4x4 camera-to-world (re-orthonormalised here)
    <root>/<scene>/TrainSplit.txt, TestSplit.txt       optional, lines "sequence1", ...
    <root>/<scene>/camera-intrinsics.txt     optional 3x3 depth-camera K (else f=585, c=(320,240))
    <root>/<scene>/color-intrinsics.txt      optional 3x3 colour-camera K (else f=525, c=(320,240))
    <root>/<scene>/depth-to-color.txt        optional 4x4 T_color_from_depth (else the Kinect's)

    ``root`` may also be a single scene folder (one holding ``seq-XX`` folders).

    Colour and depth come from the Kinect's two cameras and are not registered; the poses and
    ``camera-intrinsics.txt`` are the depth camera's. Frames are therefore served on the colour
    camera: depth is reprojected into the colour image (z-buffered), ``K`` is the colour K and
    the pose is the colour camera's. Without this a pixel's GT 3-D point is off by up to ~30 px
    (the focal lengths differ by 11 %) and PnP poses are biased ~10 cm along the optical axis.
    ``a2si-synth`` writes both optional files (one camera, identity), which turns this off.

RGB-D Scenes v2 (University of Washington)::

    <root>/imgs/scene_XX/NNNNN-color.png               colour, 640x480
    <root>/imgs/scene_XX/NNNNN-depth.png               uint16 in units of 0.1 mm, 0 invalid
    <root>/pc/XX.pose                                  line i = frame i: "qw qx qy qz tx ty tz"
                                                       (camera-to-world; frame 0 is identity)

Splits. 7-Scenes: ``test`` = the sequences of ``TestSplit.txt``; the official split has no
validation part, so ``val`` = the last sequence of ``TrainSplit.txt`` of every scene with at
least two training sequences and ``train`` = the other training sequences. A scene without
split files belongs to every split (``all`` sequences). RGB-D v2: scenes 1-8 train, 9-10 val,
11-14 test (the paper's protocol).

Malformed pose or intrinsics files raise a ValueError naming the file, the line and what is
wrong (count of values, a non-number, NaN/Inf, a block that is no rotation).

Frame selection. ``frames`` keeps the frames whose index (the number in the file name) is in
it: a ``range``, any iterable of ints, a ``slice`` or a ``(start, end)`` pair (end exclusive).

One module of about 500 lines for both layouts: the two readers (a class each) share the
``Frame`` / ``Sequence`` / ``Reader`` types, the frame selection, the image loaders and the
strict file parsers, which are most of it; ``open_reader`` is the one entry point.
"""
from __future__ import annotations

import abc
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from a2si_core.geometry import (backproject_depth, invert_transform, make_transform,
                                orthonormalize, project, transform_points)

DATASETS = ("7scenes", "rgbdv2")
SPLITS = ("train", "val", "test", "all")

SEVEN_SCENES_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])  # depth
# The 7-Scenes colour camera is not calibrated by the dataset; these are the values the
# relocalisation literature uses for it (DSAC*, ACE: focal 525 and the generic Kinect v1
# depth-to-colour extrinsics of the LIRIS calibration, ~2.6 cm baseline along x).
SEVEN_SCENES_COLOR_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_T_COLOR_FROM_DEPTH = np.array([
    [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
    [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
    [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
    [0.0, 0.0, 0.0, 1.0]])
SEVEN_SCENES_DEPTH_SCALE = 1e-3        # metres per depth unit (millimetres)
SEVEN_SCENES_INVALID_DEPTH = 65535     # Kinect "no reading" code, besides 0
RGBDV2_K = np.array([[570.3, 0.0, 320.0], [0.0, 570.3, 240.0], [0.0, 0.0, 1.0]])
RGBDV2_DEPTH_SCALE = 1e-4              # metres per depth unit (0.1 mm)
RGBDV2_SPLITS = {"train": range(1, 9), "val": range(9, 11), "test": range(11, 15)}
# Largest entry change re-orthonormalisation may make to a 7-Scenes pose rotation: the real
# files drift by <= 1.3e-4 (printed to 8 digits); a scaled, sheared or mirrored block is far off.
POSE_ROTATION_TOL = 1e-2
# Largest |norm - 1| of an RGB-D v2 quaternion (printed to 6 digits: real ones are within 2e-5);
# beyond it the line is corrupt rather than rounded.
QUATERNION_NORM_TOL = 1e-2


def load_color(path: str | Path) -> np.ndarray:
    """Colour image file -> HxWx3 uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read colour image '{path}'")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_depth(path: str | Path, depth_scale: float, invalid_values: tuple[int, ...] = (),
               max_depth: float | None = None, depth_camera: "DepthCamera | None" = None,
               K_color: np.ndarray | None = None) -> np.ndarray:
    """uint16 depth PNG -> HxW float32 metres; 0, ``invalid_values`` and depths beyond
    ``max_depth`` become 0 (invalid). With ``depth_camera`` the depth is registered to the
    colour camera ``K_color``."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot read depth image '{path}'")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ValueError(f"depth image '{path}' is {raw.dtype} {raw.shape}, expected HxW uint16")
    depth = raw.astype(np.float32) * np.float32(depth_scale)
    bad = raw == 0
    for value in invalid_values:
        bad |= raw == value
    if max_depth is not None:
        bad |= depth > max_depth
    depth[bad] = 0.0
    if depth_camera is not None:
        if K_color is None:
            raise ValueError("registering depth to colour needs the colour camera's K")
        depth = depth_camera.register(depth, K_color)
    return depth


@dataclass(frozen=True)
class DepthCamera:
    """A depth sensor separate from the colour camera: its K and ``T_color_from_depth``."""
    K: np.ndarray
    T_color_from_depth: np.ndarray

    def register(self, depth: np.ndarray, K_color: np.ndarray) -> np.ndarray:
        """Depth image of this camera -> z-depth on the colour camera's pixel grid (same size).

        Each valid depth pixel is back-projected, moved into the colour camera and splatted to
        its nearest colour pixel, keeping the nearest surface; colour pixels no depth pixel
        lands on are 0 (invalid).
        """
        h, w = depth.shape
        pts, _ = backproject_depth(depth, self.K)
        uv, zc = project(K_color, transform_points(self.T_color_from_depth, pts))
        front = zc > 1e-6
        uv, zc = uv[front], zc[front]
        uc, vc = np.round(uv).astype(np.int64).T
        inside = (uc >= 0) & (uc < w) & (vc >= 0) & (vc < h)
        idx, zc = vc[inside] * w + uc[inside], zc[inside]
        order = np.lexsort((zc, idx))                 # by pixel, nearest first
        idx, zc = idx[order], zc[order]
        first = np.unique(idx, return_index=True)[1]
        flat = np.zeros(h * w, dtype=np.float32)
        flat[idx[first]] = zc[first]
        return flat.reshape(h, w)

    def is_identity(self, K_color: np.ndarray) -> bool:
        """Whether depth is already on the colour camera (same K, identity extrinsics)."""
        return bool(np.allclose(self.K, K_color)
                    and np.allclose(self.T_color_from_depth, np.eye(4)))


@dataclass
class Frame:
    """One RGB-D frame with its ground-truth pose.

    ``T_world_from_cam`` maps the colour camera's (OpenCV) coordinates to the sequence's world
    frame and ``K`` is the colour camera's; ``depth_scale`` is metres per raw depth unit.
    ``depth_camera`` is set where the depth file comes from another camera (7-Scenes): depth
    is then registered to the colour camera on loading.
    """
    scene: str
    seq: str
    index: int
    color_path: Path
    depth_path: Path
    T_world_from_cam: np.ndarray
    K: np.ndarray
    depth_scale: float
    invalid_depth: tuple[int, ...] = ()
    depth_camera: DepthCamera | None = None

    def load_color(self) -> np.ndarray:
        """HxWx3 uint8 RGB."""
        return load_color(self.color_path)

    def load_depth(self, max_depth: float | None = None) -> np.ndarray:
        """HxW float32 metres on the colour camera, 0 = invalid (and beyond ``max_depth``)."""
        return load_depth(self.depth_path, self.depth_scale, self.invalid_depth, max_depth,
                          self.depth_camera, self.K)


@dataclass
class Sequence:
    """Consecutive frames sharing one world frame, sorted by index."""
    scene: str
    name: str
    frames: list[Frame] = field(default_factory=list)
    split: str | None = None            # "train" / "val" / "test"; None = no official split


class Reader(abc.ABC):
    """Common interface: ``sequences()`` yields the selected ``Sequence`` objects."""
    dataset = ""

    def __init__(self, root: str | Path, split: str = "all", scenes: Iterable[str] | None = None,
                 frames=None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"dataset root '{self.root}' is not a directory")
        if split not in SPLITS:
            raise ValueError(f"unknown split '{split}', expected one of {SPLITS}")
        self.split = split
        self.scenes = None if scenes is None else set(scenes)
        self.frame_filter = frame_selector(frames)

    @abc.abstractmethod
    def sequences(self) -> Iterator[Sequence]:
        """The selected sequences, frames sorted by index."""

    def _keep_split(self, seq_split: str | None) -> bool:
        return self.split == "all" or seq_split is None or seq_split == self.split


def frame_selector(frames):
    """Normalise a frame selection to a predicate on frame indices (None keeps all)."""
    if frames is None:
        return lambda i: True
    if isinstance(frames, slice):
        start = 0 if frames.start is None else frames.start
        stop = np.inf if frames.stop is None else frames.stop
        step = 1 if frames.step is None else frames.step
        return lambda i: start <= i < stop and (i - start) % step == 0
    if isinstance(frames, tuple) and len(frames) == 2 and all(
            x is None or isinstance(x, (int, np.integer)) for x in frames):
        return frame_selector(slice(frames[0], frames[1]))
    if isinstance(frames, range):
        return lambda i: i in frames
    try:
        keep = {int(i) for i in frames}
    except TypeError:
        raise ValueError(f"frames must be a range, slice, (start, end) or ints, got {frames!r}")
    return lambda i: i in keep


def parse_frame_range(text: str, open_ends: bool = True) -> slice:
    """'START:END' (END exclusive) -> slice, for command lines; with ``open_ends`` either side
    may be empty ('450:' = from 450 on). The one parser of frame ranges: ``sources.parse_frames``
    reads its comma-separated lists with it."""
    m = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*", text)
    if m is None or not (open_ends or (m.group(1) and m.group(2))):
        raise ValueError(f"frame range '{text}' is not START:END (e.g. 0:450)")
    start = int(m.group(1)) if m.group(1) else None
    stop = int(m.group(2)) if m.group(2) else None
    if start is not None and stop is not None and stop <= start:
        raise ValueError(f"frame range '{text}' is empty")
    return slice(start, stop)


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, line) of the non-blank lines of a text file."""
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a text file ({e.reason} at byte {e.start})") from None
    return [(n, line) for n, line in enumerate(text.splitlines(), 1) if line.strip()]


def _parse_numbers(path: Path, lineno: int, line: str, count: int, layout: str) -> np.ndarray:
    """One whitespace-separated line of exactly ``count`` finite numbers, or a ValueError
    naming the file, the line and what is wrong."""
    values = line.split()
    if len(values) != count:
        raise ValueError(f"{path}:{lineno}: {len(values)} values, expected {count} "
                         f"({layout}): '{line.strip()}'")
    numbers = np.empty(count, dtype=np.float64)
    for i, value in enumerate(values):
        try:
            numbers[i] = float(value)
        except ValueError:
            raise ValueError(f"{path}:{lineno}: '{value}' is not a number: "
                             f"'{line.strip()}'") from None
    if not np.all(np.isfinite(numbers)):
        raise ValueError(f"{path}:{lineno}: non-finite value (NaN or Inf): '{line.strip()}'")
    return numbers


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """A text file holding a rows x cols matrix of finite numbers (one row a line, blank lines
    ignored) -> float64 array; any other content is a ValueError naming the file and line."""
    lines = _data_lines(path)
    if len(lines) != rows:
        raise ValueError(f"{path}: {len(lines)} non-blank lines, expected the {rows} rows of a "
                         f"{rows}x{cols} matrix")
    return np.stack([_parse_numbers(path, n, line, cols, f"a row of a {rows}x{cols} matrix")
                     for n, line in lines])


_SEQ_DIR = re.compile(r"seq-(\d+)$")
_7S_FRAME = re.compile(r"frame-(\d+)\.depth\.png$")


class SevenScenesReader(Reader):
    """7-Scenes: see the module docstring for the layout and the split rule."""
    dataset = "7scenes"

    def scene_dirs(self) -> list[Path]:
        """The scene folders under the root (the root itself when it holds seq-KK folders)."""
        if any(_SEQ_DIR.match(p.name) for p in self.root.iterdir() if p.is_dir()):
            return [self.root]
        return sorted(p for p in self.root.iterdir()
                      if p.is_dir() and any(_SEQ_DIR.match(q.name) for q in p.iterdir()))

    @staticmethod
    def read_split_file(path: Path) -> list[str]:
        """'sequence3' lines -> ['seq-03']; malformed lines are an error naming the file."""
        names = []
        for line in path.read_text().split():
            m = re.fullmatch(r"sequence(\d+)", line.strip())
            if m is None:
                raise ValueError(f"unexpected line '{line}' in {path}")
            names.append(f"seq-{int(m.group(1)):02d}")
        return names

    def sequence_splits(self, scene_dir: Path) -> dict[str, str]:
        """{sequence name: "train" | "val" | "test"} from TrainSplit.txt / TestSplit.txt; the
        last training sequence is "val" when there are at least two."""
        train_file, test_file = scene_dir / "TrainSplit.txt", scene_dir / "TestSplit.txt"
        splits: dict[str, str] = {}
        if train_file.is_file():
            train = self.read_split_file(train_file)
            for name in train:
                splits[name] = "train"
            if len(train) >= 2:
                splits[train[-1]] = "val"
        if test_file.is_file():
            for name in self.read_split_file(test_file):
                splits[name] = "test"
        return splits

    @staticmethod
    def intrinsics(scene_dir: Path, name: str = "camera-intrinsics.txt",
                   default: np.ndarray = SEVEN_SCENES_K) -> np.ndarray:
        """The 3x3 K in ``scene_dir/name`` (``default`` when there is no such file); a K that
        is not a pinhole with positive focal lengths is a ValueError naming the file."""
        path = scene_dir / name
        if not path.is_file():
            return default.copy()
        K = read_matrix(path, 3, 3)
        if not np.array_equal(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
            raise ValueError(f"{path}: not a pinhole K, expected rows [fx s cx], [0 fy cy], "
                             f"[0 0 1], got {K.tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{path}: focal lengths must be positive, got fx={K[0, 0]:g}, "
                             f"fy={K[1, 1]:g}")
        return K

    @staticmethod
    def read_pose(path: Path) -> np.ndarray:
        """A 4x4 rigid transform file, its rotation re-orthonormalised; a last row other than
        0 0 0 1 or a block far from a rotation is a ValueError naming the file."""
        T = read_matrix(path, 4, 4)
        if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"{path}: the last row of a rigid transform must be 0 0 0 1, got "
                             f"{' '.join(f'{v:g}' for v in T[3])}")
        R = orthonormalize(T[:3, :3])
        drift = float(np.abs(R - T[:3, :3]).max())
        if drift > POSE_ROTATION_TOL:
            raise ValueError(f"{path}: the 3x3 block is no rotation (re-orthonormalising it moves "
                             f"an entry by {drift:.3g} > {POSE_ROTATION_TOL:g}; det "
                             f"{np.linalg.det(T[:3, :3]):.3g})")
        return make_transform(R, T[:3, 3])

    def cameras(self, scene_dir: Path) -> tuple[np.ndarray, DepthCamera | None]:
        """(colour K, depth camera or None when depth is already on the colour camera)."""
        depth_K = self.intrinsics(scene_dir)
        color_K = self.intrinsics(scene_dir, "color-intrinsics.txt", SEVEN_SCENES_COLOR_K)
        extrinsics = scene_dir / "depth-to-color.txt"
        T = (self.read_pose(extrinsics) if extrinsics.is_file()
             else SEVEN_SCENES_T_COLOR_FROM_DEPTH.copy())
        camera = DepthCamera(depth_K, T)
        return color_K, (None if camera.is_identity(color_K) else camera)

    def sequences(self) -> Iterator[Sequence]:
        """Every selected sequence (scenes, split, frames), scene by scene, in name order."""
        for scene_dir in self.scene_dirs():
            scene = scene_dir.name
            if self.scenes is not None and scene not in self.scenes:
                continue
            splits = self.sequence_splits(scene_dir)
            K, depth_camera = self.cameras(scene_dir)
            T_depth_from_color = (np.eye(4) if depth_camera is None
                                  else invert_transform(depth_camera.T_color_from_depth))
            for seq_dir in sorted(p for p in scene_dir.iterdir() if _SEQ_DIR.match(p.name)):
                seq_name = f"seq-{int(_SEQ_DIR.match(seq_dir.name).group(1)):02d}"
                seq_split = splits.get(seq_name) if splits else None
                if splits and seq_split is None:
                    warnings.warn(f"{seq_dir} is in neither split file; skipped")
                    continue
                if not self._keep_split(seq_split):
                    continue
                frames = []
                for depth_path in sorted(seq_dir.glob("frame-*.depth.png")):
                    index = int(_7S_FRAME.search(depth_path.name).group(1))
                    if not self.frame_filter(index):
                        continue
                    stem = depth_path.name[: -len(".depth.png")]
                    color = next((seq_dir / f"{stem}.color.{ext}" for ext in ("png", "jpg")
                                  if (seq_dir / f"{stem}.color.{ext}").is_file()), None)
                    pose = seq_dir / f"{stem}.pose.txt"
                    missing = ([f"{stem}.color.png|jpg"] if color is None else []) + (
                        [pose.name] if not pose.is_file() else [])
                    if missing:
                        raise ValueError(f"frame {depth_path} lacks {' and '.join(missing)}")
                    frames.append(Frame(scene, seq_name, index, color, depth_path,
                                        self.read_pose(pose) @ T_depth_from_color, K.copy(),
                                        SEVEN_SCENES_DEPTH_SCALE, (SEVEN_SCENES_INVALID_DEPTH,),
                                        depth_camera))
                if frames:
                    yield Sequence(scene, seq_name, frames, seq_split)


_V2_SCENE = re.compile(r"scene_(\d+)$")
_V2_FRAME = re.compile(r"(\d+)-depth\.png$")


def quaternion_pose(qw: float, qx: float, qy: float, qz: float, tx: float, ty: float,
                    tz: float) -> np.ndarray:
    """(w, x, y, z) quaternion + translation -> 4x4 transform (quaternion normalised first)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"degenerate quaternion {q}")
    R = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()    # scipy: (x, y, z, w); normalises
    return make_transform(R, [tx, ty, tz])


def read_rgbdv2_poses(path: Path) -> list[np.ndarray]:
    """``pc/XX.pose`` -> one 4x4 camera-to-world transform per non-blank line; a malformed line
    is a ValueError naming the file and the line."""
    poses = []
    for lineno, line in _data_lines(path):
        values = _parse_numbers(path, lineno, line, 7, "qw qx qy qz tx ty tz")
        norm = float(np.linalg.norm(values[:4]))
        if abs(norm - 1.0) > QUATERNION_NORM_TOL:
            raise ValueError(f"{path}:{lineno}: quaternion norm {norm:.6g} is not 1 (within "
                             f"{QUATERNION_NORM_TOL:g}), no rotation: '{line.strip()}'")
        poses.append(quaternion_pose(*values))
    return poses


class RGBDScenesV2Reader(Reader):
    """RGB-D Scenes v2: one sequence per scene; see the module docstring for the layout."""
    dataset = "rgbdv2"

    @staticmethod
    def scene_split(number: int) -> str | None:
        """The split of scene number ``number`` (``RGBDV2_SPLITS``), None outside them."""
        return next((name for name, r in RGBDV2_SPLITS.items() if number in r), None)

    def sequences(self) -> Iterator[Sequence]:
        """Every selected scene under imgs/ as one sequence, in folder-name order."""
        imgs = self.root / "imgs"
        if not imgs.is_dir():
            raise ValueError(f"'{self.root}' has no imgs/ folder (RGB-D Scenes v2 layout)")
        for scene_dir in sorted(p for p in imgs.iterdir() if p.is_dir()):
            m = _V2_SCENE.match(scene_dir.name)
            if m is None:
                continue
            number = int(m.group(1))
            scene = f"scene_{number:02d}"
            if self.scenes is not None and not {scene, scene_dir.name} & self.scenes:
                continue
            seq_split = self.scene_split(number)
            if not self._keep_split(seq_split):
                continue
            pose_path = self.root / "pc" / f"{number:02d}.pose"
            if not pose_path.is_file():
                warnings.warn(f"{scene_dir} has no pose file {pose_path}; skipped")
                continue
            poses = read_rgbdv2_poses(pose_path)
            frames = []
            for depth_path in sorted(scene_dir.glob("*-depth.png")):
                index = int(_V2_FRAME.search(depth_path.name).group(1))
                if not self.frame_filter(index):
                    continue
                if index >= len(poses):
                    raise ValueError(f"{depth_path}: frame {index} has no line in {pose_path} "
                                     f"({len(poses)} poses)")
                color = depth_path.with_name(depth_path.name.replace("-depth.png", "-color.png"))
                if not color.is_file():
                    raise ValueError(f"frame {depth_path} lacks its colour image {color.name}")
                frames.append(Frame(scene, scene, index, color, depth_path, poses[index],
                                    RGBDV2_K.copy(), RGBDV2_DEPTH_SCALE))
            if frames:
                yield Sequence(scene, scene, frames, seq_split)


def open_reader(dataset: str, root: str | Path, split: str = "all",
                scenes: Iterable[str] | None = None, frames=None) -> Reader:
    """Reader for ``dataset`` ('7scenes' or 'rgbdv2') under ``root``.

    ``split``: 'train' | 'val' | 'test' | 'all'; ``scenes``: scene names to keep (None = all);
    ``frames``: frame-index selection (range, slice, (start, end) or ints; None = all).
    """
    readers = {"7scenes": SevenScenesReader, "rgbdv2": RGBDScenesV2Reader}
    if dataset not in readers:
        raise ValueError(f"unknown dataset '{dataset}', expected one of {DATASETS}")
    return readers[dataset](root, split=split, scenes=scenes, frames=frames)
