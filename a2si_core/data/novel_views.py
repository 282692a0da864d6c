"""Novel training views: a coloured cloud fused from real RGB-D frames, rendered from camera
poses near (and beyond) the recorded ones by z-buffered point splatting.

For training: the renderer makes images the recorded trajectory never saw, so that matching
is trained on views that are not memorised; the network never sees a rendered view at
inference. ``render_view`` is also what map mode's alignment to a coloured map draws the
map with (a2si_core.map_alignment), at half the image size and without inpainting.

- **Fusion** (``fuse_colored_cloud``): every ``pixel_stride``-th valid depth pixel of each
  frame (<= ``max_depth``) is back-projected with its colour, moved into the world by the
  frame's GT pose and averaged per voxel (``voxel_size``, 1.5 cm by default: finer than the
  2.5 cm fragments, so a rendered image keeps texture). Position and colour are means over
  every depth sample that fell into the voxel, whichever frame it came from.
- **Rendering** (``render_view``): each point is a disc whose radius is ``splat_radius``
  voxels projected at its depth (so a voxel-spaced surface is covered without gaps at any
  distance). The nearest splat of a pixel fixes its surface; splats up to
  ``surface_tolerance`` behind it belong to the same surface and are blended with Gaussian
  weights of their distance to the pixel, farther ones are hidden. Pixels no splat reaches
  are filled from their neighbours only where enough of them are valid and agree in depth
  (a hole inside a surface, not a gap between a foreground and a background); the others stay
  invalid (depth 0). The image's invalid pixels are inpainted from their surroundings so the
  network sees no artificial black edges where the cloud ends (their depth stays invalid, so
  they are never supervised).
- **Pose perturbation** (``perturbed_view``): the recorded camera is moved by a random
  translation (uniform in a ball of ``max_translation``) and turned about a random axis by at
  most ``max_rotation_deg``; a pose is rejected when its centre lies within ``min_clearance``
  of the cloud (inside an object) or when the rendered cloud covers less than
  ``min_coverage`` of the image (checked on a small render, ``check_scale``).

A ``RenderedView`` has what a real ``Frame`` offers for training: ``load_color()``,
``load_depth()`` (z-depth on the image's own camera), ``K`` and ``T_world_from_cam``.

Over 400 lines on purpose: fusion, rendering and pose perturbation are the three steps of
one training-data source, share ``ColoredCloud`` and the render settings, and are used
together (``a2si_core.data.training_mix``); the notes above are their common reference."""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Iterable

import cv2
import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from a2si_core.data.fragments import FUSION_STRIDE, MAX_DEPTH
from a2si_core.data.readers import Frame
from a2si_core.geometry import backproject_depth, make_transform, transform_points

RENDER_VOXEL_SIZE = 0.015           # metres; fused cloud for rendering (fragments use 2.5 cm)
# Voxel cells are packed into one int64 key with this many bits per axis (signed offset):
# +-2^20 cells is +-15 km at 1.5 cm, far beyond any room.
_CELL_BITS = 21
_CELL_OFFSET = 1 << (_CELL_BITS - 1)
# Frames whose per-voxel sums are merged at once: bounds memory to a few frames' samples.
_MERGE_EVERY = 25
# Splat fragments generated per batch (pixels x points): bounds the temporary arrays.
_FRAGMENT_BATCH = 4_000_000
_INPAINT_RADIUS_PX = 3              # cv2.inpaint neighbourhood for the image's invalid pixels


# --------------------------------------------------------------------------------------------
# Fusion
# --------------------------------------------------------------------------------------------

@dataclass
class ColoredCloud:
    """A fused, voxelised, coloured cloud.

    points: (N,3) float32, world frame of the frames it was fused from.
    colors: (N,3) uint8 RGB, mean colour of the voxel's samples.
    counts: (N,) int64 depth samples averaged into each point (weights for re-voxelising).
    voxel_size: metres; the spacing of the points, which sets the splat size.
    """
    points: np.ndarray
    colors: np.ndarray
    counts: np.ndarray
    voxel_size: float

    def __post_init__(self):
        n = len(self.points)
        if (np.shape(self.points) != (n, 3) or np.shape(self.colors) != (n, 3)
                or np.shape(self.counts) != (n,)):
            raise ValueError(f"a ColoredCloud needs points (N,3), colors (N,3) and counts (N,), "
                             f"got {np.shape(self.points)}, {np.shape(self.colors)}, "
                             f"{np.shape(self.counts)}")
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")

    def __len__(self) -> int:
        return len(self.points)

    @functools.cached_property
    def tree(self) -> cKDTree:
        """KD-tree of the points (clearance checks), built on first use."""
        return cKDTree(self.points)

    def downsample(self, voxel_size: float) -> "ColoredCloud":
        """The same cloud on coarser voxels: count-weighted means, so every depth sample keeps
        its weight (close to fusing the frames at ``voxel_size`` directly)."""
        if voxel_size < self.voxel_size:
            raise ValueError(f"downsample to {voxel_size} m would be finer than the cloud's "
                             f"{self.voxel_size} m voxels")
        w = self.counts.astype(np.float64)[:, None]
        keys = _cell_keys(self.points.astype(np.float64), voxel_size)
        values = np.concatenate([self.points * w, self.colors * w], axis=1)
        keys, sums, counts = _reduce(keys, values, self.counts)
        return _cloud_from_sums(sums, counts, voxel_size)


def _cell_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,3) metres -> (N,) int64 key of each point's voxel."""
    cell = np.floor(points / voxel_size).astype(np.int64) + _CELL_OFFSET
    if len(cell) and (cell.min() < 0 or cell.max() >= 1 << _CELL_BITS):
        raise ValueError(f"points span more than {_CELL_OFFSET} voxels of {voxel_size} m from "
                         f"the origin: too far for the voxel key")
    return (cell[:, 0] << (2 * _CELL_BITS)) | (cell[:, 1] << _CELL_BITS) | cell[:, 2]


def _reduce(keys: np.ndarray, values: np.ndarray, counts: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum ``values`` (N,C) and ``counts`` (N,) per key -> (sorted unique keys, sums, counts)."""
    unique, inverse = np.unique(keys, return_inverse=True)
    sums = np.stack([np.bincount(inverse, values[:, c], len(unique))
                     for c in range(values.shape[1])], axis=1)
    return unique, sums, np.bincount(inverse, counts, len(unique)).astype(np.int64)


def _cloud_from_sums(sums: np.ndarray, counts: np.ndarray, voxel_size: float) -> ColoredCloud:
    mean = sums / counts[:, None]
    return ColoredCloud(mean[:, :3].astype(np.float32),
                        np.clip(np.round(mean[:, 3:6]), 0, 255).astype(np.uint8),
                        counts, voxel_size)


def fuse_colored_cloud(frames: Iterable[Frame], voxel_size: float = RENDER_VOXEL_SIZE,
                       max_depth: float = MAX_DEPTH, pixel_stride: int = FUSION_STRIDE,
                       progress: bool = False) -> ColoredCloud:
    """Fuse the colour and depth of ``frames`` into one voxelised cloud in their world frame.

    Args:
        frames: RGB-D frames with GT poses (colour and depth on the same camera, as the
            readers serve them).
        voxel_size: metres per voxel.
        max_depth: farther depth is ignored (metres).
        pixel_stride: every n-th pixel in both directions is back-projected.
        progress: tqdm bar over the frames.
    Returns:
        ColoredCloud (points sorted by voxel key; equal input gives equal output).
    """
    frames = list(frames)
    if not frames:
        raise ValueError("fuse_colored_cloud needs at least one frame")
    if pixel_stride < 1:
        raise ValueError(f"pixel_stride must be >= 1, got {pixel_stride}")
    keys = np.zeros(0, np.int64)
    sums = np.zeros((0, 6))
    counts = np.zeros(0, np.int64)
    pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for i, f in enumerate(tqdm(frames, desc="fusing coloured cloud", unit="frame",
                               disable=not progress)):
        depth, rgb = f.load_depth(max_depth=max_depth), f.load_color()
        if rgb.shape[:2] != depth.shape:
            raise ValueError(f"frame {f.scene}/{f.seq}/{f.index}: colour {rgb.shape[:2]} and "
                             f"depth {depth.shape} differ in size")
        pts, uv = backproject_depth(depth, f.K, stride=pixel_stride)
        world = transform_points(f.T_world_from_cam, pts)
        values = np.concatenate([world, rgb[uv[:, 1], uv[:, 0]].astype(np.float64)], axis=1)
        pending.append(_reduce(_cell_keys(world, voxel_size), values,
                               np.ones(len(world), np.int64)))
        if len(pending) == _MERGE_EVERY or i == len(frames) - 1:
            keys, sums, counts = _reduce(np.concatenate([keys] + [p[0] for p in pending]),
                                         np.concatenate([sums] + [p[1] for p in pending]),
                                         np.concatenate([counts] + [p[2] for p in pending]))
            pending = []
    if len(keys) == 0:
        raise ValueError(f"no valid depth within {max_depth} m in the {len(frames)} frames")
    return _cloud_from_sums(sums, counts, voxel_size)


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------

@dataclass
class RenderConfig:
    """Point-splatting settings (lengths in metres unless noted)."""
    # Splat radius in voxel sizes: >= 1/sqrt(2) covers a voxel-spaced surface seen face-on
    # (the few gaps of centroids off their voxel centres are left to the hole filling); larger
    # discs fatten foreground edges (on redkitchen 1.0 had 7.5 % of pixels > 5 cm off, 0.75 5.3 %).
    splat_radius: float = 0.75
    # Gaussian blending weight's sigma, in voxel sizes projected at the splat's depth.
    blend_sigma: float = 0.5
    # Largest splat radius in pixels: a point a few cm from the lens must not paint the image.
    max_splat_px: float = 12.0
    near: float = 0.1                   # nearer points are not drawn
    far: float = MAX_DEPTH              # farther points are not drawn (the training depth limit)
    # Splats this far (plus surface_tolerance_rel x depth) behind a pixel's nearest splat are
    # the same surface and blend into it; farther ones are hidden behind it.
    surface_tolerance: float = 0.02
    surface_tolerance_rel: float = 0.01
    hole_fill_radius: int = 1           # pixels: hole filling looks at a (2r+1)^2 window
    # A hole pixel is filled when at least this share of its window is valid ...
    hole_fill_min_valid: float = 0.5
    # ... and those neighbours' depths lie within this fraction of their mean depth.
    hole_fill_max_spread: float = 0.03
    inpaint_image: bool = True          # fill the image's invalid pixels from their surroundings

    def __post_init__(self):
        for name in ("splat_radius", "blend_sigma", "max_splat_px", "far"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RenderConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.near < self.far:
            raise ValueError(f"RenderConfig needs 0 <= near < far, got {self.near}, {self.far}")
        if self.surface_tolerance < 0 or self.surface_tolerance_rel < 0:
            raise ValueError("RenderConfig surface tolerances must be >= 0")
        if self.hole_fill_radius < 0 or not 0 <= self.hole_fill_min_valid <= 1:
            raise ValueError(f"RenderConfig needs hole_fill_radius >= 0 and hole_fill_min_valid "
                             f"in [0, 1], got {self.hole_fill_radius}, {self.hole_fill_min_valid}")


@dataclass
class RenderedView:
    """A rendered camera view, usable in place of a real frame for training.

    image: (H,W,3) uint8 RGB.
    depth: (H,W) float32 z-depth in metres on this camera, 0 = invalid.
    valid: (H,W) bool, depth > 0.
    K: (3,3) intrinsics; T_world_from_cam: (4,4) camera pose in the cloud's world frame.
    """
    image: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    T_world_from_cam: np.ndarray

    @property
    def coverage(self) -> float:
        """Share of the image's pixels with a rendered depth."""
        return float(self.valid.mean())

    def load_color(self) -> np.ndarray:
        """(H,W,3) uint8 RGB, as ``Frame.load_color``."""
        return self.image

    def load_depth(self, max_depth: float | None = None) -> np.ndarray:
        """(H,W) float32 metres, 0 invalid (and beyond ``max_depth``), as ``Frame.load_depth``."""
        if max_depth is None:
            return self.depth
        return np.where(self.depth <= max_depth, self.depth, np.float32(0.0))


def scaled_size(shape: tuple, scale: float) -> tuple[int, int]:
    """(H, W) of an image of ``shape`` (H, W, ...) at ``scale`` times the resolution, each
    side at least 1 pixel: the size ``scaled_intrinsics``'s K is for."""
    return max(1, round(shape[0] * scale)), max(1, round(shape[1] * scale))


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """K of the same camera at ``scale`` times the resolution (pixel centres kept aligned)."""
    S = np.diag([scale, scale, 1.0])
    Ks = S @ np.asarray(K, np.float64)
    Ks[:2, 2] += 0.5 * scale - 0.5
    return Ks


def splat_zbuffer(uv: np.ndarray, z: np.ndarray, radius_px: np.ndarray,
                  image_size: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discs of ``radius_px`` around projected points, with a z-buffer.

    Args:
        uv: (N,2) float pixel projections (u, v); z: (N,) their depths, all > 0.
        radius_px: (N,) disc radius in pixels.
        image_size: (H, W).
    Returns:
        zbuf (H*W,) float32 nearest splat depth per pixel (inf where none), and the splat
        fragments: pixel (F,) int64 flat index, point (F,) int64 index into ``uv``,
        d2 (F,) float32 squared pixel distance to the point's projection.
    """
    h, w = image_size
    # float32 / int32 temporaries: the fragment arrays are the renderer's whole cost
    uv = np.asarray(uv, np.float32)
    r2 = np.asarray(radius_px, np.float32) ** 2
    centre = np.round(uv).astype(np.int32)
    reach = np.ceil(radius_px).astype(np.int64)
    pix_parts, point_parts, d2_parts = [], [], []
    for r in np.unique(reach):
        dv, du = (a.ravel().astype(np.int32) for a in np.mgrid[-r:r + 1, -r:r + 1])
        members = np.flatnonzero(reach == r)
        step = max(1, _FRAGMENT_BATCH // len(du))
        for start in range(0, len(members), step):
            idx = members[start:start + step]
            pu = centre[idx, 0:1] + du                                  # (n, (2r+1)^2)
            pv = centre[idx, 1:2] + dv
            d2 = (pu - uv[idx, 0:1]) ** 2 + (pv - uv[idx, 1:2]) ** 2
            keep = (d2 <= r2[idx, None]) & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
            pix_parts.append(pv[keep].astype(np.int64) * w + pu[keep])
            point_parts.append(np.broadcast_to(idx[:, None], keep.shape)[keep])
            d2_parts.append(d2[keep])
    pix = np.concatenate(pix_parts) if pix_parts else np.zeros(0, np.int64)
    point = np.concatenate(point_parts) if point_parts else np.zeros(0, np.int64)
    d2 = np.concatenate(d2_parts) if d2_parts else np.zeros(0, np.float32)
    zbuf = np.full(h * w, np.inf, np.float32)
    np.minimum.at(zbuf, pix, z[point].astype(np.float32))
    return zbuf, pix, point, d2


def _fill_holes(depth: np.ndarray, color: np.ndarray, cfg: RenderConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """Fill invalid pixels whose window neighbours are mostly valid and agree in depth."""
    if cfg.hole_fill_radius == 0:
        return depth, color
    valid = depth > 0
    size = 2 * cfg.hole_fill_radius + 1
    kernel = np.ones((size, size), np.uint8)
    box = functools.partial(cv2.boxFilter, ddepth=-1, ksize=(size, size), normalize=False,
                            borderType=cv2.BORDER_CONSTANT)
    n = box(valid.astype(np.float32))
    mean_depth = box(depth) / np.maximum(n, 1)
    # far/near extremes of the valid neighbours: invalid pixels must count as neither
    hi = cv2.dilate(depth, kernel)
    lo = cv2.erode(np.where(valid, depth, np.float32(np.inf)), kernel)
    fill = (~valid & (n >= cfg.hole_fill_min_valid * size * size)
            & (hi - lo <= cfg.hole_fill_max_spread * mean_depth))
    if not fill.any():
        return depth, color
    depth, color = depth.copy(), color.copy()
    depth[fill] = mean_depth[fill]
    weight = valid.astype(np.float32)[..., None]
    mean_color = np.stack([box(color[..., c] * weight[..., 0]) for c in range(3)], -1)
    color[fill] = mean_color[fill] / n[fill][:, None]
    return depth, color


def _project_cloud(points: np.ndarray, T_world_from_cam: np.ndarray, K: np.ndarray,
                   near: float, far: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points -> (indices with near < z <= far, their (M,2) pixels, (M,) depths)."""
    R, t = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    # einsum rather than matmul: BLAS threads crawl on an oversubscribed CPU
    pts = np.einsum("ij,jk->ik", points - t.astype(np.float32), R.astype(np.float32))
    z = pts[:, 2]
    keep = np.flatnonzero((z > max(near, 1e-6)) & (z <= far))
    pts = pts[keep].astype(np.float64)
    z = pts[:, 2]
    uv = np.einsum("ij,kj->ik", pts, K[:2])[:, :2] / z[:, None]
    return keep, uv, z


def render_view(cloud: ColoredCloud, T_world_from_cam: np.ndarray, K: np.ndarray,
                image_size: tuple[int, int], cfg: RenderConfig | None = None) -> RenderedView:
    """Render ``cloud`` from a camera by z-buffered point splatting (see the module docstring).

    Args:
        cloud: the coloured cloud (world frame).
        T_world_from_cam: (4,4) camera pose.
        K: (3,3) intrinsics; image_size: (H, W) of the rendered image.
        cfg: RenderConfig (defaults if None).
    Returns:
        RenderedView with image (H,W,3) uint8, depth (H,W) float32 (0 invalid), valid (H,W).
    """
    cfg = cfg or RenderConfig()
    K = np.asarray(K, np.float64)
    T_world_from_cam = np.asarray(T_world_from_cam, np.float64)
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K must be a 3x3 pinhole matrix with positive focal lengths, got {K}")
    if T_world_from_cam.shape != (4, 4) or not np.isfinite(T_world_from_cam).all():
        raise ValueError(f"T_world_from_cam must be a finite 4x4 matrix, got shape "
                         f"{T_world_from_cam.shape}")
    h, w = (int(s) for s in image_size)
    if h < 1 or w < 1:
        raise ValueError(f"image_size must be positive (H, W), got {image_size}")
    keep, uv, z = _project_cloud(cloud.points, T_world_from_cam, K, cfg.near, cfg.far)
    spacing_px = K[0, 0] * cloud.voxel_size / z                        # voxel seen at its depth
    radius = np.minimum(cfg.splat_radius * spacing_px, cfg.max_splat_px)
    # only splats that reach the image
    near_image = ((uv[:, 0] > -radius) & (uv[:, 0] < w - 1 + radius)
                  & (uv[:, 1] > -radius) & (uv[:, 1] < h - 1 + radius))
    keep, uv, z = keep[near_image], uv[near_image], z[near_image]
    spacing_px, radius = spacing_px[near_image], radius[near_image]
    zbuf, pix, point, d2 = splat_zbuffer(uv, z, radius, (h, w))
    zf = z[point]
    front = zbuf[pix]
    same_surface = zf <= front + cfg.surface_tolerance + cfg.surface_tolerance_rel * front
    pix, point, d2, zf = pix[same_surface], point[same_surface], d2[same_surface], zf[same_surface]
    sigma = cfg.blend_sigma * spacing_px[point]
    weight = np.exp(-0.5 * d2 / (sigma * sigma))
    wsum = np.bincount(pix, weight, h * w)
    hit = wsum > 0
    depth = np.zeros(h * w, np.float32)
    depth[hit] = np.bincount(pix, weight * zf, h * w)[hit] / wsum[hit]
    rgb = cloud.colors[keep[point]].astype(np.float64)
    color = np.zeros((h * w, 3), np.float32)
    for c in range(3):
        color[hit, c] = np.bincount(pix, weight * rgb[:, c], h * w)[hit] / wsum[hit]
    depth, color = _fill_holes(depth.reshape(h, w), color.reshape(h, w, 3), cfg)
    valid = depth > 0
    image = np.clip(np.round(color), 0, 255).astype(np.uint8)
    if cfg.inpaint_image and valid.any() and not valid.all():
        image = cv2.inpaint(image, (~valid).astype(np.uint8), _INPAINT_RADIUS_PX,
                            cv2.INPAINT_TELEA)
    return RenderedView(image, depth, valid, K.copy(), T_world_from_cam.copy())


# --------------------------------------------------------------------------------------------
# Pose perturbation
# --------------------------------------------------------------------------------------------

@dataclass
class PerturbConfig:
    """How far a novel view may lie from the recorded camera, and when it is rejected."""
    max_translation: float = 0.5        # metres; new centre uniform in this ball around the old
    max_rotation_deg: float = 25.0      # geodesic angle to the recorded orientation, at most
    min_coverage: float = 0.6           # share of the image the rendered cloud must cover
    min_clearance: float = 0.3          # metres from the new centre to the nearest cloud point
    max_tries: int = 10                 # poses drawn before giving up (None returned)
    check_scale: float = 0.25           # resolution of the coverage check render

    def __post_init__(self):
        if self.max_translation < 0 or not 0 <= self.max_rotation_deg <= 180:
            raise ValueError(f"PerturbConfig needs max_translation >= 0 and max_rotation_deg in "
                             f"[0, 180], got {self.max_translation}, {self.max_rotation_deg}")
        if not 0 <= self.min_coverage <= 1 or self.min_clearance < 0:
            raise ValueError(f"PerturbConfig needs min_coverage in [0, 1] and min_clearance >= 0,"
                             f" got {self.min_coverage}, {self.min_clearance}")
        if self.max_tries < 1 or not 0 < self.check_scale <= 1:
            raise ValueError(f"PerturbConfig needs max_tries >= 1 and check_scale in (0, 1], "
                             f"got {self.max_tries}, {self.check_scale}")


def random_camera_motion(rng: np.random.Generator, max_translation: float,
                         max_rotation_deg: float) -> np.ndarray:
    """(4,4) T_old_from_new: a turn by an angle uniform in [0, ``max_rotation_deg``] about a
    random axis and a centre displacement uniform in the ball of radius ``max_translation``
    (metres)."""
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    angle = np.radians(rng.uniform(0.0, max_rotation_deg))
    R, _ = cv2.Rodrigues(axis * angle)
    direction = rng.normal(size=3)
    direction /= max(np.linalg.norm(direction), 1e-12)
    radius = max_translation * rng.random() ** (1.0 / 3.0)       # uniform in the ball's volume
    return make_transform(R, direction * radius)


@dataclass
class NovelView:
    """A view rendered at a perturbed pose: the view, its pose relative to the recorded camera
    (``T_recorded_from_cam``, 4x4) and how many poses were drawn to find it."""
    view: RenderedView
    T_recorded_from_cam: np.ndarray
    tries: int = 1


def perturbed_view(cloud: ColoredCloud, T_world_from_recorded: np.ndarray, K: np.ndarray,
                   image_size: tuple[int, int], rng: np.random.Generator,
                   perturb: PerturbConfig | None = None, render: RenderConfig | None = None,
                   accept: Callable[[RenderedView], bool] | None = None) -> NovelView | None:
    """Render ``cloud`` from a random pose near a recorded camera.

    Args:
        cloud: fused coloured cloud (world frame).
        T_world_from_recorded: (4,4) pose of the recorded camera.
        K: (3,3) intrinsics; image_size: (H, W) of the recorded (and rendered) image.
        rng: the only source of randomness (same state, same view).
        perturb, render: settings (defaults if None).
        accept: optional extra test on the small check render (e.g. overlap with a fragment).
    Returns:
        NovelView, or None when none of ``max_tries`` poses passed the checks.
    """
    perturb = perturb or PerturbConfig()
    render = render or RenderConfig()
    h, w = image_size
    small = (max(1, round(h * perturb.check_scale)), max(1, round(w * perturb.check_scale)))
    K_small = scaled_intrinsics(K, perturb.check_scale)
    for tries in range(1, perturb.max_tries + 1):
        motion = random_camera_motion(rng, perturb.max_translation, perturb.max_rotation_deg)
        T = np.asarray(T_world_from_recorded, np.float64) @ motion
        if perturb.min_clearance > 0:
            dist, _ = cloud.tree.query(T[:3, 3], k=1)
            if dist < perturb.min_clearance:
                continue
        check = render_view(cloud, T, K_small, small, render)
        if check.coverage < perturb.min_coverage or (accept is not None and not accept(check)):
            continue
        return NovelView(render_view(cloud, T, K, (h, w), render), motion, tries)
    return None
