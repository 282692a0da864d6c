"""Photo textures of ``a2si-synth``: surfaces textured with crops of real photographs.

Procedural textures look unlike real rooms, and a model trained on them alone does not carry
over to real rooms it has never seen. A ``PhotoMaterial`` is a random crop of a real photograph
(rescaled, optionally mirrored, colour-jittered) mapped onto an object by box (tri-planar)
projection in the object's frame: every face direction (+-x, +-y, +-z) shows the crop at its
own offset, tiled with mirror repeats so no seam shows. Like the procedural materials it is
tied to geometry and identical from every view.

The photographs come from ``photo_paths``: a folder of images, or a 7-Scenes root (a scene
folder holding ``seq-KK``, or a folder of scenes) with an optional frame selection. The user
chooses them and must keep validation frames out: e.g. redkitchen frames ``0:275,475:600`` for
the far-view split (docs/training.md#generalisation-sets), since a crop of a validation frame
rendered into a training room leaks that frame's appearance into training. Nothing is copied:
the images are read where they are, and only the ones a room draws are loaded.
"""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Sequence

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from a2si_core.data.readers import SevenScenesReader, load_color, open_reader

PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
TEXTURE_PX = 256                    # side of the square texture a crop is rescaled to
CROP_FRACTION = (0.25, 0.8)         # crop side / the photo's shorter side
CROP_ASPECT = (0.75, 4 / 3)         # crop width / height
TILE_M = (0.4, 1.6)                 # metres of surface one texture tile covers
# Walls and ceiling are plain paint in the procedural room (strong texture sits on things
# with relief): a photo there keeps its colour and grain but only this much of its contrast.
SUBTLE_CONTRAST = (0.15, 0.35)
# Colour jitter at strength 1: brightness and contrast factors 1 +- these, saturation
# 1 +- SATURATION, hue shifted by up to HUE_DEG.
BRIGHTNESS, CONTRAST, SATURATION, HUE_DEG = 0.2, 0.25, 0.3, 15.0
PHOTO_SALT = 0x9407                 # the room's photo draws: rng [seed, PHOTO_SALT]


def photo_paths(spec: str | Path, frames: str | None = None) -> list[Path]:
    """The photographs of ``spec``, in a fixed order (a seed draws the same ones every time).

    spec: a 7-Scenes root (the colour image of every selected frame of every sequence) or a
    folder of images (its ``*.png|jpg|jpeg|bmp`` files, not recursive; ``*.depth.png`` skipped).
    frames: 7-Scenes only, 'START:END[,START:END...]' (END exclusive) selecting frame indices
    in every sequence, e.g. '0:275,475:600'. A ValueError names what is wrong.
    """
    root = Path(spec)
    if not root.is_dir():
        raise ValueError(f"photo textures '{spec}' is not a folder (a folder of images or a "
                         f"7-Scenes root)")
    # imported here: sources pulls in the preparation code, which a default render never needs
    from a2si_core.data.sources import parse_frames
    ranges = parse_frames(frames)
    if SevenScenesReader(root).scene_dirs():
        keep = None if ranges is None else [i for r in ranges for i in r]
        reader = open_reader("7scenes", root, frames=keep)
        paths = [f.color_path for seq in reader.sequences() for f in seq.frames]
        what = f"7-Scenes root '{spec}'" + ("" if frames is None else f" frames {frames}")
        if frames is None:
            warnings.warn(f"photo textures from every frame of {spec}: if some are validation "
                          f"frames, keep them out with photo frames (e.g. 0:275,475:600)")
    else:
        if ranges is not None:
            raise ValueError(f"photo frames '{frames}' select 7-Scenes frames, but '{spec}' "
                             f"is a folder of images, not a 7-Scenes root")
        paths = sorted(p for p in root.iterdir() if p.is_file()
                       and p.suffix.lower() in PHOTO_EXTENSIONS
                       and not p.name.endswith(".depth.png"))
        what = f"folder '{spec}'"
    if not paths:
        raise ValueError(f"no photographs in {what}")
    return paths


@functools.lru_cache(maxsize=32)
def _load_photo(path: str) -> np.ndarray:
    """A photo as HxWx3 uint8 RGB, read-only (shared by the cache)."""
    img = load_color(path)
    if min(img.shape[:2]) < 8:
        raise ValueError(f"photo '{path}' is {img.shape[1]}x{img.shape[0]}, too small to crop")
    img.setflags(write=False)
    return img


def _mirror(x: np.ndarray, n: int) -> np.ndarray:
    """Continuous texel coordinate -> [0, n] under mirror repeats (period 2n)."""
    x = np.mod(x, 2 * n)
    return np.where(x > n, 2 * n - x, x)


@dataclass
class PhotoMaterial:
    """A crop of a photograph on an object: ``texture`` (T,T,3) in [0,1], ``tile`` metres per
    texture side, ``offsets`` (6,2) tile fractions per face direction, ``source`` the photo."""
    texture: np.ndarray
    tile: float
    offsets: np.ndarray
    source: str
    needs_normals: ClassVar[bool] = True   # the projection picks the face by its normal

    def color(self, p: np.ndarray, normal: np.ndarray | None = None) -> np.ndarray:
        """(N,3) object-frame points and their (N,3) object-frame normals -> (N,3) albedo."""
        if normal is None or len(normal) != len(p):
            raise ValueError("a photo texture needs the surface normal of every point")
        axis = np.argmax(np.abs(normal), axis=1)
        face = 2 * axis + (normal[np.arange(len(p)), axis] > 0)
        # the two other axes span the face; z is "up" (image rows run down) on vertical faces
        u = np.where(axis == 0, p[:, 1], p[:, 0])
        v = np.where(axis == 2, p[:, 1], -p[:, 2])
        n = len(self.texture)
        cols = _mirror((u / self.tile + self.offsets[face, 0]) * n, n) - 0.5
        rows = _mirror((v / self.tile + self.offsets[face, 1]) * n, n) - 0.5
        coords = np.stack([rows, cols])
        return np.stack([map_coordinates(self.texture[..., c], coords, order=1, mode="nearest")
                         for c in range(3)], 1).astype(np.float64)


def _jitter_colour(rgb: np.ndarray, rng, strength: float, subtle: bool) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter of an (H,W,3) float32 image in [0,1];
    the draws happen whatever ``strength``, so it changes no other draw of the room."""
    gain = 1.0 + strength * rng.uniform(-BRIGHTNESS, BRIGHTNESS)
    contrast = 1.0 + strength * rng.uniform(-CONTRAST, CONTRAST)
    saturation = 1.0 + strength * rng.uniform(-SATURATION, SATURATION)
    hue = strength * rng.uniform(-HUE_DEG, HUE_DEG)
    if subtle:
        contrast *= rng.uniform(*SUBTLE_CONTRAST)
    if saturation != 1.0 or hue != 0.0:
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)          # float32: H in degrees
        hsv[..., 0] = np.mod(hsv[..., 0] + hue, 360.0)
        hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0, 1)
        rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    mean = rgb.reshape(-1, 3).mean(0)
    return np.clip((mean + (rgb - mean) * contrast) * gain, 0, 1).astype(np.float32)


def random_photo_material(rng, photos: Sequence[Path], subtle: bool = False,
                          jitter: float = 1.0) -> PhotoMaterial:
    """A ``PhotoMaterial`` drawn from ``rng``: one of ``photos``, a random crop of it (side
    CROP_FRACTION of the shorter side, aspect CROP_ASPECT) rescaled to TEXTURE_PX, mirrored
    with probability 1/2, colour-jittered at ``jitter`` (0 keeps the photo's colours), with
    low contrast where ``subtle`` (it replaces plain paint)."""
    path = photos[int(rng.integers(len(photos)))]
    img = _load_photo(str(path))
    h, w = img.shape[:2]
    side = rng.uniform(*CROP_FRACTION) * min(h, w)
    aspect = np.exp(rng.uniform(*np.log(CROP_ASPECT)))
    ch = int(round(min(h, max(4.0, side / np.sqrt(aspect)))))
    cw = int(round(min(w, max(4.0, side * np.sqrt(aspect)))))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    crop = img[y0:y0 + ch, x0:x0 + cw]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if min(ch, cw) > TEXTURE_PX else cv2.INTER_LINEAR
    tex = cv2.resize(np.ascontiguousarray(crop), (TEXTURE_PX, TEXTURE_PX),
                     interpolation=interp).astype(np.float32) / 255.0
    tex = _jitter_colour(tex, rng, jitter, subtle)
    return PhotoMaterial(tex, float(rng.uniform(*TILE_M)), rng.random((6, 2)), path.name)
