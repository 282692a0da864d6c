"""Point-cloud fragments fused from consecutive depth frames, image/fragment overlap, pairs.

Protocol (the paper's, after 2D3D-MATR):
- A sequence's selected frames are cut, in order, into windows of ``fragment_frames`` (25)
  consecutive frames; an incomplete last window is dropped. Each window's depth maps are
  back-projected (every ``FUSION_STRIDE``-th pixel), moved into one frame with the GT poses,
  fused and voxelised (``voxel_size`` 2.5 cm: one point per occupied voxel, the centroid of its
  points). With ``with_colors`` each point also gets the colour image's RGB at its depth
  pixel (the readers serve depth registered to the colour camera, pixel for pixel), averaged
  per voxel the same way as the positions.
- Reference frame of a fragment: the camera frame of its *anchor*, the middle frame of the
  window (position ``fragment_frames // 2``, i.e. the 13th of 25). ``T_world_from_fragment`` is
  that frame's ``T_world_from_cam``. (The middle rather than the first frame keeps the pair of
  an image with its own window from having an exactly identity ground truth.)
- Images are the frames at positions 0, ``image_stride``, 2 ``image_stride``, ... of the
  selected frames (default stride 25: one image per fragment window, at its first frame).
- Overlap of an image with a fragment: the fraction of the image's valid depth pixels
  (sampled every ``pixel_stride`` pixels, depth <= ``max_depth``) whose back-projected point,
  moved by the GT poses, has a fragment point within ``overlap_radius`` (3.75 cm, the GT
  correspondence threshold). It is the share of what the camera sees that the cloud covers,
  in [0, 1]; the depth is used only to build the dataset, never by the model.
- Pairs: every (image, fragment) of the same sequence with overlap >= ``min_overlap``
  (0.3 on RGB-D Scenes v2, 0.5 on 7-Scenes). The ground truth of a pair is
  ``T_cam_from_cloud = inv(T_world_from_cam(image)) @ T_world_from_fragment``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from a2si_core.data.readers import Frame
from a2si_core.geometry import backproject_depth, invert_transform

FRAGMENT_FRAMES = 25
VOXEL_SIZE = 0.025
OVERLAP_RADIUS = 0.0375
MAX_DEPTH = 6.0                     # metres; the baseline's depth limit
MIN_OVERLAP = {"7scenes": 0.5, "rgbdv2": 0.3}
# every 2nd pixel: a pixel's footprint is <= 1 cm up to 6 m, so 2.5 cm voxels see no difference
FUSION_STRIDE = 2


@dataclass
class Fragment:
    """A fused cloud: ``points`` (N,3) float32 in the anchor camera frame, ``colors`` (N,3)
    uint8 RGB per point or None (fused without colour)."""
    scene: str
    seq: str
    start: int                      # first frame index of the window
    end: int                        # last frame index of the window (inclusive)
    anchor: int                     # frame index whose camera frame the points are in
    T_world_from_fragment: np.ndarray
    points: np.ndarray
    colors: np.ndarray | None = None

    @property
    def name(self) -> str:
        """``<seq>/frag-<start>-<end>``: the fragment's id (its PLY's path under the scene)."""
        return f"{self.seq}/frag-{self.start:06d}-{self.end:06d}"


def voxel_means(points: np.ndarray, voxel_size: float, colors: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """(N,3) -> (M,3) float64 centroids of the occupied voxels, sorted by voxel (x, then y,
    then z index); each voxel's points are summed in input order, so equal input gives equal
    bits (open3d's threaded hash-map reduction does not). ``colors`` (N,3) float64, if
    given, are averaged over the same voxels: (M,3) float64, else None."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N,3), got shape {points.shape}")
    if len(points) == 0:
        return points.reshape(0, 3), None if colors is None else colors.reshape(0, 3)
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or Inf; they have no voxel")
    cell = np.floor(points / voxel_size).astype(np.int64)
    lo = cell.min(axis=0)
    cell -= lo
    span = cell.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0 ** 62:
        raise ValueError(f"cloud spans {span.tolist()} voxels of {voxel_size} m: too many for "
                         f"one int64 voxel key")
    key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
    # stable: the summation order inside a voxel is the input order on every numpy build
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1])))
    counts = np.diff(np.append(starts, len(key)))[:, None]
    means = np.add.reduceat(points[order], starts, axis=0) / counts
    if colors is None:
        return means, None
    return means, np.add.reduceat(colors[order], starts, axis=0) / counts


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,3) -> (M,3) float32, one point (the centroid, computed in float64) per occupied
    voxel, sorted by voxel (x, then y, then z index); bit-reproducible for equal input."""
    return np.ascontiguousarray(voxel_means(points, voxel_size)[0], dtype=np.float32)


def fragment_windows(frames: list[Frame], fragment_frames: int = FRAGMENT_FRAMES
                     ) -> list[list[Frame]]:
    """Consecutive complete windows of ``fragment_frames`` frames (incomplete tail dropped)."""
    if fragment_frames < 1:
        raise ValueError(f"fragment_frames must be >= 1, got {fragment_frames}")
    n = len(frames) // fragment_frames
    return [frames[i * fragment_frames:(i + 1) * fragment_frames] for i in range(n)]


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    # einsum rather than matmul: BLAS threads crawl on an oversubscribed CPU
    return np.einsum("ij,kj->ik", points, T[:3, :3]) + T[:3, 3]


def fuse_fragment(frames: list[Frame], voxel_size: float = VOXEL_SIZE,
                  max_depth: float = MAX_DEPTH, pixel_stride: int = FUSION_STRIDE,
                  with_colors: bool = False) -> Fragment:
    """Fuse the depth of ``frames`` into one voxelised cloud in the middle frame's camera frame.

    ``with_colors``: also decode every frame's colour image (about as costly as its depth) and
    give each point the mean RGB of its depth pixels; positions are the same either way.
    """
    if not frames:
        raise ValueError("fuse_fragment needs at least one frame")
    anchor = frames[len(frames) // 2]
    T_frag_from_world = invert_transform(anchor.T_world_from_cam)
    parts, color_parts = [], []
    for f in frames:
        depth = f.load_depth(max_depth=max_depth)
        pts, uv = backproject_depth(depth, f.K, stride=pixel_stride)
        rgb = None
        if with_colors:
            # depth is served on the colour camera's pixel grid (readers.DepthCamera.register),
            # so a depth pixel's colour is the colour image's pixel at the same (u, v)
            image = f.load_color()
            if image.shape[:2] != depth.shape:
                raise ValueError(f"frame {f.scene}/{f.seq}/{f.index}: colour {image.shape[:2]} "
                                 f"and depth {depth.shape} differ in size")
            rgb = image[uv[:, 1], uv[:, 0]].astype(np.float64)
        # voxelising each frame first bounds memory; the second pass merges the frames.
        # float64 until the end, so only the final centroids are rounded to float32
        pts, rgb = voxel_means(pts, voxel_size, rgb)
        parts.append(_transform(T_frag_from_world @ f.T_world_from_cam, pts))
        color_parts.append(rgb)
    points, rgb = voxel_means(np.concatenate(parts, axis=0), voxel_size,
                               np.concatenate(color_parts, axis=0) if with_colors else None)
    colors = None if rgb is None else np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    return Fragment(anchor.scene, anchor.seq, frames[0].index, frames[-1].index, anchor.index,
                    anchor.T_world_from_cam.copy(), np.ascontiguousarray(points, np.float32),
                    colors)


def image_points_world(frame: Frame, depth: np.ndarray | None = None, pixel_stride: int = 4,
                       max_depth: float = MAX_DEPTH) -> np.ndarray:
    """The image's valid depth pixels (every ``pixel_stride``) back-projected into the world."""
    if depth is None:
        depth = frame.load_depth(max_depth=max_depth)
    else:
        depth = np.where(depth <= max_depth, depth, 0.0)
    pts, _ = backproject_depth(depth, frame.K, stride=pixel_stride)
    return _transform(frame.T_world_from_cam, pts)


class FragmentIndex:
    """A fragment's points in world coordinates with a KD-tree, for overlap queries."""

    def __init__(self, fragment: Fragment):
        self.fragment = fragment
        self.points_world = _transform(fragment.T_world_from_fragment,
                                       fragment.points.astype(np.float64))
        self.tree = cKDTree(self.points_world) if len(self.points_world) else None
        if len(self.points_world):
            self.lo, self.hi = self.points_world.min(0), self.points_world.max(0)

    def overlap(self, image_world: np.ndarray, radius: float = OVERLAP_RADIUS) -> float:
        """Fraction of ``image_world`` (P,3) points with a fragment point within ``radius``."""
        if len(image_world) == 0 or self.tree is None:
            return 0.0
        near_box = np.all((image_world >= self.lo - radius) & (image_world <= self.hi + radius), 1)
        if not near_box.any():
            return 0.0
        dist, _ = self.tree.query(image_world[near_box], k=1, distance_upper_bound=radius)
        return float(np.count_nonzero(np.isfinite(dist))) / len(image_world)


def image_fragment_overlap(frame: Frame, fragment: Fragment, depth: np.ndarray | None = None,
                           radius: float = OVERLAP_RADIUS, pixel_stride: int = 4,
                           max_depth: float = MAX_DEPTH) -> float:
    """Overlap of one image (its GT depth and pose) with one fragment; see the module docstring."""
    return FragmentIndex(fragment).overlap(
        image_points_world(frame, depth, pixel_stride, max_depth), radius)


def image_frames(frames: list[Frame], image_stride: int = FRAGMENT_FRAMES) -> list[Frame]:
    """Frames at positions 0, stride, 2*stride, ... of the selection."""
    if image_stride < 1:
        raise ValueError(f"image_stride must be >= 1, got {image_stride}")
    return frames[::image_stride]


def select_pairs(images: list[Frame], fragments: list[Fragment], min_overlap: float,
                 radius: float = OVERLAP_RADIUS, pixel_stride: int = 4,
                 max_depth: float = MAX_DEPTH) -> list[dict]:
    """All (image, fragment) pairs with overlap >= ``min_overlap``.

    Returns dicts {image: Frame, fragment: int (index into ``fragments``), overlap: float,
    T_cam_from_cloud: (4,4)} ordered by image then fragment.
    """
    if not 0.0 <= min_overlap <= 1.0:
        raise ValueError(f"min_overlap must lie in [0, 1], got {min_overlap}")
    indices = [FragmentIndex(f) for f in fragments]
    pairs = []
    for frame in images:
        world = image_points_world(frame, None, pixel_stride, max_depth)
        T_cam_from_world = invert_transform(frame.T_world_from_cam)
        for j, idx in enumerate(indices):
            ov = idx.overlap(world, radius)
            if ov >= min_overlap:
                T = T_cam_from_world @ idx.fragment.T_world_from_fragment
                pairs.append({"image": frame, "fragment": j, "overlap": ov, "T_cam_from_cloud": T})
    return pairs
