"""Global search of a coloured map by renderings at candidate viewpoints (no prior pose).

Why: the network's global search (``localization.grid_crops`` + ``registrar.search_map``)
registers the image against map crops with no idea where the camera is, and in rooms the
network never saw it rarely finds the pose (MODEL_CARD.md), while the view step
(``view_matching``) registers almost every image from a viewpoint within about 0.4 m and
20 deg of the camera. So the search here looks for such a viewpoint:

1. ``candidate_viewpoints``: camera poses over the map's free space. Positions on a grid of
   pitch ``position_step`` over the map's extent widened by ``expand`` (an RGB-D camera stands
   back from what it sees), at least ``clearance`` from every map point; at each, ``yaw_steps``
   headings around the map's ``up`` axis at each of ``pitches_deg``, the camera upright (its
   image's down along -up). A pose is kept when enough surface (10 cm cells of the map) lies
   in its view at ``depth_min``-``depth_max`` and little nearer; the kept poses, most surface
   first, are thinned so that none lies within ``nms_m`` and ``nms_deg`` of a better one, at
   most ``max_views``.
2. ``ViewIndex.build``: each viewpoint's rendering (``novel_views.render_view`` of the map's
   points in its frustum, at the view step's scale) gets ALIKED keypoints, and each keypoint
   with a rendered depth its map point. Built once per map and camera (minutes for a kitchen
   on one core: the Localizer builds it on a worker thread), optionally cached on disk keyed by
   the map's content, the intrinsics and these settings.
3. ``ViewIndex.retrieve``: the image's ALIKED descriptors against every view's first
   ``retrieval_keypoints``; a view scores its mutual nearest matches of cosine
   ``>= min_similarity`` (the strict cosine keeps chance matches, which every view has a few
   hundred of, out of the score). The ``top_views`` best views are then matched in full (mutual
   nearest over all their keypoints) and PnP-RANSAC over those 2-D-3-D matches gives each a
   pose; the poses with at least ``min_inliers`` PnP inliers, most inliers first, are the
   search's hypotheses.

The caller (``Localizer``) registers the image at the best hypothesis as at any prior (the crop
there, the view step first, the acceptance gate), so a hypothesis is never published unchecked.
Poses are ``T_cam_from_map``, frames as in docs/ARCHITECTURE.md. Nothing here sees depth
images or ground truth.
"""
from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from a2si_core.config import PnPConfig
from a2si_core.data.novel_views import ColoredCloud, RenderConfig, render_view, scaled_intrinsics
from a2si_core.geometry import invert_transform
from a2si_core.localization import MapIndex, far_outliers
from a2si_core.model.matching import mutual_topk_mask
from a2si_core.pnp import solve_pnp
from a2si_core.view_matching import ViewMatcher, front_depth

log = logging.getLogger(__name__)

# Surface is counted in cells of this side (m): one sample per occupied cell, so a count is
# an area, whatever the map's point density.
_SURFACE_CELL_M = 0.1
# Candidate poses are scored per position against the surface cells within reach; this many
# positions at most (a map whose free space needs more raises, naming the numbers).
MAX_POSITIONS = 50_000
# Bump when the index's contents change: cached indices of another version are rebuilt.
_INDEX_VERSION = 1


@dataclass(frozen=True)
class ViewSearchConfig:
    """Settings of the global view search (module docstring); the node's parameters set
    ``up`` and ``max_views``, the rest are fixed here."""
    # The map frame's up axis (REP 103: z up). Viewpoints turn around it and keep the camera
    # upright; a map whose frame is tilted by more than ~15 deg needs it set.
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    # Camera positions: grid pitch (m), how far beyond the map's extent (1st-99th percentile
    # per axis), and the free space a position needs around it.
    position_step: float = 0.5
    expand: float = 1.0
    clearance: float = 0.3
    # Headings per position (every 30 deg) and pitches (level, and 25 deg down as a handheld
    # or robot camera looking at a counter or the floor ahead).
    yaw_steps: int = 12
    pitches_deg: tuple[float, ...] = (0.0, -25.0)
    # A viewpoint sees the surface between these depths (the view step's working range:
    # nearer renderings are a few splats, farther ones too coarse) ...
    depth_min: float = 0.5
    depth_max: float = 3.5
    # ... at least this much of it (m^2, counted in 10 cm cells: ~40 % of a 2 m view) ...
    min_surface_m2: float = 1.5
    # ... and at most this share of what it sees nearer than depth_min (a wall at its nose).
    max_near_share: float = 0.2
    # Thinning: a viewpoint within both of these of a better one is dropped; at most
    # max_views are kept (each costs a rendering and its keypoints once, ~0.15 s here, and
    # ~180 KB of index).
    nms_m: float = 0.25
    nms_deg: float = 15.0
    max_views: int = 1000
    # Rendering scale (the view step's) and keypoints per rendering.
    scale: float = 0.5
    max_keypoints: int = 1024
    # Retrieval: each view's first (strongest) keypoints scored against the image, and the
    # cosine a mutual nearest match needs to count.
    retrieval_keypoints: int = 256
    min_similarity: float = 0.75
    # The best views matched in full, PnP over their matches (pixels of the image) and the
    # inliers a hypothesis needs (the registration at it then needs the view step's own).
    top_views: int = 5
    reprojection_px: float = 6.0
    iterations: int = 1000
    min_inliers: int = 12

    def __post_init__(self) -> None:
        up = np.asarray(self.up, np.float64)
        if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-6:
            raise ValueError(f"up must be a non-zero 3-vector, got {self.up}")
        for name in ("position_step", "clearance", "depth_min", "depth_max", "scale",
                     "nms_m", "reprojection_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.depth_max > self.depth_min:
            raise ValueError(f"depth_max {self.depth_max} must exceed depth_min {self.depth_min}")
        if self.expand < 0 or self.min_surface_m2 < 0 or not 0 <= self.max_near_share <= 1:
            raise ValueError("expand and min_surface_m2 must be >= 0, max_near_share in [0, 1]")
        for name in ("yaw_steps", "max_views", "max_keypoints", "retrieval_keypoints",
                     "top_views", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.min_inliers < 4 or not self.pitches_deg:
            raise ValueError("min_inliers must be >= 4 and pitches_deg non-empty")
        if not self.scale <= 1:
            raise ValueError(f"scale must be in (0, 1], got {self.scale}")


def upright_rotations(up: np.ndarray, yaw_steps: int, pitches_deg: tuple[float, ...]
                      ) -> np.ndarray:
    """(yaw_steps * len(pitches), 3, 3) ``R_map_from_cam`` of upright cameras (OpenCV axes:
    x right, y down along -up, z forward) at every heading and pitch (negative: down)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    seed = np.eye(3)[np.argmin(np.abs(up))]           # the axis least along up
    east = np.cross(up, seed)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    out = []
    for k in range(yaw_steps):
        yaw = 2 * np.pi * k / yaw_steps
        for pitch in np.deg2rad(np.asarray(pitches_deg, np.float64)):
            forward = np.cos(pitch) * (np.cos(yaw) * east + np.sin(yaw) * north) + np.sin(pitch) * up
            right = np.cross(forward, up)
            right /= np.linalg.norm(right)
            out.append(np.stack([right, np.cross(forward, right), forward], axis=1))
    return np.array(out)


def candidate_viewpoints(points: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                         cfg: ViewSearchConfig) -> list[np.ndarray]:
    """Step 1 of the module docstring: (4, 4) ``T_map_from_cam`` viewpoints, best first.

    Args:
        points: (N, 3) map points (far outliers are ignored).
        K: (3, 3) intrinsics of the camera at ``image_size`` (H, W).
    Raises:
        ValueError: the free space needs more than ``MAX_POSITIONS`` positions at this pitch.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[~far_outliers(pts)] if len(pts) > 10 else pts
    if len(pts) == 0:
        return []
    cells = np.unique(np.floor(pts / _SURFACE_CELL_M).astype(np.int64), axis=0)
    surface = (cells + 0.5) * _SURFACE_CELL_M                 # (S, 3) one sample per cell
    lo = np.percentile(pts, 1, axis=0) - cfg.expand
    hi = np.percentile(pts, 99, axis=0) + cfg.expand
    axes = [np.arange(lo[d] + cfg.position_step / 2, hi[d], cfg.position_step) for d in range(3)]
    count = int(np.prod([max(len(a), 1) for a in axes]))
    if count > MAX_POSITIONS:
        raise ValueError(f"the map's extent {np.round(hi - lo, 1).tolist()} m needs {count} "
                         f"camera positions at {cfg.position_step} m (> {MAX_POSITIONS}): "
                         f"raise the position step or crop the map")
    positions = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    free = cKDTree(pts).query(positions, distance_upper_bound=cfg.clearance)[0] > cfg.clearance
    positions = positions[free]
    rotations = upright_rotations(np.asarray(cfg.up), cfg.yaw_steps, cfg.pitches_deg)
    surface_tree = cKDTree(surface)
    h, w = image_size
    min_cells = cfg.min_surface_m2 / _SURFACE_CELL_M ** 2
    scored = []                                               # (cells seen, T_map_from_cam)
    for position, near in zip(positions,
                              surface_tree.query_ball_point(positions, cfg.depth_max * 1.8)):
        if len(near) < min_cells:
            continue
        local = surface[near] - position                      # (M, 3)
        cam = np.einsum("md,odk->omk", local, rotations)      # (O, M, 3) camera coordinates
        z = cam[..., 2]
        zs = np.maximum(z, 1e-6)
        u = cam[..., 0] / zs * K[0, 0] + K[0, 2]
        v = cam[..., 1] / zs * K[1, 1] + K[1, 2]
        in_view = (z > 0.05) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        seen = (in_view & (z >= cfg.depth_min) & (z <= cfg.depth_max)).sum(axis=1)
        nearer = (in_view & (z < cfg.depth_min)).sum(axis=1)
        for o in np.flatnonzero((seen >= min_cells)
                                & (nearer <= cfg.max_near_share * in_view.sum(axis=1))):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = rotations[o], position
            scored.append((int(seen[o]), T))
    scored.sort(key=lambda s: -s[0])
    kept: list[np.ndarray] = []
    kept_pos = np.zeros((0, 3))
    kept_fwd = np.zeros((0, 3))
    cos_nms = np.cos(np.deg2rad(cfg.nms_deg))
    for _, T in scored:
        if len(kept):
            close = np.linalg.norm(kept_pos - T[:3, 3], axis=1) < cfg.nms_m
            # upright cameras differ by their viewing direction alone
            if np.any(close & (kept_fwd @ T[:3, 2] > cos_nms)):
                continue
        kept.append(T)
        kept_pos = np.vstack([kept_pos, T[:3, 3]])
        kept_fwd = np.vstack([kept_fwd, T[:3, 2]])
        if len(kept) >= cfg.max_views:
            break
    return kept


@dataclass
class Hypothesis:
    """A pose from the retrieval: ``T_cam_from_map``, its PnP inliers, which view gave it
    and that view's retrieval score."""
    T_cam_from_map: np.ndarray
    num_inliers: int
    view: int
    score: int


class ViewIndex:
    """ALIKED keypoints of the map rendered at candidate viewpoints (module docstring).

    Arrays (V views, L = max_keypoints):
        T_map_from_view (V, 4, 4); descriptors (V, L, 128) float16, zero-padded;
        points (V, L, 3) float32 map points of the keypoints; counts (V,) int64 valid rows.
    """

    def __init__(self, key: str, T_map_from_view: np.ndarray, descriptors: np.ndarray,
                 points: np.ndarray, counts: np.ndarray, cfg: ViewSearchConfig):
        self.key, self.cfg = key, cfg
        self.T_map_from_view = T_map_from_view
        self.descriptors = descriptors
        self.points = points
        self.counts = counts

    @property
    def num_views(self) -> int:
        return len(self.counts)

    @staticmethod
    def cache_key(map_key: str, K: np.ndarray, image_size: tuple[int, int],
                  cfg: ViewSearchConfig) -> str:
        """What an index depends on: the map's content hash, the camera and the settings."""
        h = hashlib.blake2b(digest_size=16)
        h.update(f"{_INDEX_VERSION}|{map_key}|{np.round(np.asarray(K, np.float64), 4).tolist()}"
                 f"|{tuple(image_size)}|{sorted(asdict(cfg).items())}".encode())
        return h.hexdigest()

    @classmethod
    def build(cls, points: np.ndarray, colors: np.ndarray, K: np.ndarray,
              image_size: tuple[int, int], matcher: ViewMatcher, cfg: ViewSearchConfig,
              key: str, map_index: MapIndex | None = None, spacing: float | None = None,
              progress: Callable[[int, int], None] | None = None,
              show_progress: bool = False) -> "ViewIndex":
        """Render the map at every candidate viewpoint and keep its keypoints.

        Args:
            points: (N, 3) map; colors: (N, 3) uint8 RGB per point.
            K, image_size: the camera image's intrinsics and (H, W).
            matcher: the ViewMatcher whose ALIKED extracts the keypoints.
            key: ``cache_key`` of this index.
            map_index: the map's MapIndex (each rendering draws only its frustum's points).
            spacing: the map's point spacing (m); None = measured.
            progress: called as ``progress(done, total)`` after each view.
        """
        from a2si_core.map_alignment import map_spacing
        points = np.asarray(points, np.float32)
        colors = np.asarray(colors, np.uint8)
        map_index = map_index or MapIndex(points)
        spacing = map_spacing(points) if spacing is None else float(spacing)
        viewpoints = candidate_viewpoints(points, K, image_size, cfg)
        K_small = scaled_intrinsics(K, cfg.scale)
        size = (max(1, round(image_size[0] * cfg.scale)), max(1, round(image_size[1] * cfg.scale)))
        L = cfg.max_keypoints
        kept_T, descs, pts3, counts = [], [], [], []
        steps = tqdm(viewpoints, desc="view search: indexing the map", unit="view",
                     disable=not show_progress, leave=False)
        for i, T in enumerate(steps):
            idx = map_index.crop(invert_transform(T), K_small, size, 0.1, 2 * cfg.depth_max, 0.1)
            if len(idx) >= 4:
                cloud = ColoredCloud(points[idx], colors[idx], np.ones(len(idx), np.int64), spacing)
                view = render_view(cloud, T, K_small, size, RenderConfig())
                if view.coverage >= 0.3:
                    keypoints, descriptors, _ = matcher.keypoints().extract(view.image, L)
                    depth = front_depth(view.depth, keypoints.astype(np.float64),
                                        matcher.cfg.max_depth_spread)
                    has = depth > 0
                    rays = np.c_[keypoints[has], np.ones(has.sum())] @ np.linalg.inv(K_small).T
                    world = (rays * depth[has, None]) @ T[:3, :3].T + T[:3, 3]
                    n = int(has.sum())
                    d = np.zeros((L, descriptors.shape[1]), np.float16)
                    p = np.zeros((L, 3), np.float32)
                    d[:n], p[:n] = descriptors[has], world
                    kept_T.append(T), descs.append(d), pts3.append(p), counts.append(n)
            if progress is not None:
                progress(i + 1, len(viewpoints))
        if not kept_T:
            return cls(key, np.zeros((0, 4, 4)), np.zeros((0, L, 128), np.float16),
                       np.zeros((0, L, 3), np.float32), np.zeros(0, np.int64), cfg)
        return cls(key, np.array(kept_T), np.stack(descs), np.stack(pts3),
                   np.array(counts, np.int64), cfg)

    def save(self, path: str | Path) -> None:
        """Write the index to ``path`` (.npz) atomically: a temporary file beside it, renamed."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp.npz", dir=path.parent)
        os.close(fd)
        try:
            np.savez(tmp, key=np.array(self.key), T=self.T_map_from_view, D=self.descriptors,
                     X=self.points, n=self.counts)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path: str | Path, key: str, cfg: ViewSearchConfig) -> "ViewIndex | None":
        """The index cached at ``path`` when it is this ``key``'s, else None (a missing,
        unreadable or other index is rebuilt, never trusted)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) != key:
                    return None
                return cls(key, z["T"], z["D"], z["X"], z["n"], cfg)
        except (OSError, KeyError, ValueError) as exc:
            log.info("view index cache %s not used: %s", path, exc)
            return None

    def retrieve(self, keypoints: torch.Tensor, descriptors: torch.Tensor, K: np.ndarray
                 ) -> list[Hypothesis]:
        """Step 3 of the module docstring.

        Args:
            keypoints: (Q, 2) the image's ALIKED keypoints at ``cfg.scale`` (x, y).
            descriptors: (Q, 128) their unit descriptors.
            K: (3, 3) intrinsics of the full-size image.
        Returns:
            hypotheses with at least ``min_inliers`` PnP inliers, most inliers first.
        """
        cfg = self.cfg
        if self.num_views == 0 or len(descriptors) == 0:
            return []
        q = descriptors.float()
        R = min(cfg.retrieval_keypoints, self.descriptors.shape[1])
        scores = np.zeros(self.num_views, np.int64)
        for s in range(0, self.num_views, 64):
            d = torch.from_numpy(self.descriptors[s:s + 64, :R].astype(np.float32))
            valid = torch.arange(R)[None] < torch.from_numpy(self.counts[s:s + 64])[:, None]
            sim = torch.einsum("vrd,qd->vrq", d, q).masked_fill(~valid[..., None], -2.0)
            best_q = sim.argmax(dim=2)                       # (v, R) each row's best query
            best_r = sim.argmax(dim=1)                       # (v, Q) each query's best row
            mutual = torch.gather(best_r, 1, best_q) == torch.arange(R)[None]
            strong = sim.max(dim=2).values >= cfg.min_similarity
            scores[s:s + 64] = (mutual & strong & valid).sum(dim=1).numpy()
        hypotheses = []
        pixels_all = (keypoints.cpu().numpy().astype(np.float64) + 0.5) / cfg.scale - 0.5
        pnp_cfg = PnPConfig(iterations=cfg.iterations, reprojection_error=cfg.reprojection_px,
                            min_inliers=cfg.min_inliers, refine="cauchy",
                            refine_scale=cfg.reprojection_px)
        for v in np.argsort(-scores, kind="stable")[:cfg.top_views]:
            n = int(self.counts[v])
            d = torch.from_numpy(self.descriptors[v, :n].astype(np.float32))
            pairs = mutual_topk_mask(d @ q.T, 1).nonzero().numpy()   # (M, 2) (row, query)
            if len(pairs) < cfg.min_inliers:
                continue
            pnp = solve_pnp(pixels_all[pairs[:, 1]], self.points[v, pairs[:, 0]].astype(np.float64),
                            K, pnp_cfg)
            if pnp.registered:
                hypotheses.append(Hypothesis(pnp.T_cam_from_cloud, pnp.num_inliers, int(v),
                                             int(scores[v])))
        hypotheses.sort(key=lambda h: -h.num_inliers)
        return hypotheses


def cached_or_built(cache_dir: str, key: str, build: Callable[[], ViewIndex],
                    cfg: ViewSearchConfig) -> tuple[ViewIndex, str]:
    """The index from ``cache_dir`` (``<key>.npz``) when it holds it, else built (and saved
    there when ``cache_dir`` is set). Returns (index, how it came: "cache" / "built")."""
    path = Path(os.path.expanduser(cache_dir)) / f"{key}.npz" if cache_dir else None
    if path is not None and path.exists():
        index = ViewIndex.load(path, key, cfg)
        if index is not None:
            return index, "cache"
    t0 = time.monotonic()
    index = build()
    if path is not None:
        try:
            index.save(path)
        except OSError as exc:          # a read-only or full disk costs the cache, not the search
            log.warning("view index not cached at %s: %s", path, exc)
    log.info("view index: %d views in %.1f s", index.num_views, time.monotonic() - t0)
    return index, "built"


class MapViewSearch:
    """The current map's view index for the Localizer: built once per map and camera, on a
    worker thread when ``background`` (the node: images meanwhile get "indexing", the node
    stays responsive) or in the call (offline evaluation), cached in ``cache_dir`` when set.
    """

    def __init__(self, background: bool):
        self.background = background
        self._lock = threading.Lock()
        self._index: ViewIndex | None = None
        self._pending: tuple[str, Future] | None = None     # (key, build) in progress
        self._progress = (0, 0)
        self._generation = 0                                  # bumped by forget()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="a2si-view-index") \
            if background else None

    def index(self, key: str, build: Callable[[Callable[[int, int], None]], ViewIndex],
              cache_dir: str, cfg: ViewSearchConfig) -> tuple[ViewIndex | None, str]:
        """(the index for ``key``, "") when it is ready, else (None, what is happening).
        ``build(progress)`` makes it when neither memory nor the cache holds it."""
        with self._lock:
            if self._index is not None and self._index.key == key:
                return self._index, ""
            pending = self._pending if self._pending and self._pending[0] == key else None
            generation = self._generation

        def job() -> ViewIndex:
            index, _ = cached_or_built(cache_dir, key, lambda: build(self._on_progress), cfg)
            with self._lock:
                if self._generation == generation:    # not forgotten meanwhile
                    self._index = index
            return index

        if not self.background:
            return job(), ""
        if pending is None:
            with self._lock:
                self._progress = (0, 0)
                self._pending = pending = (key, self._pool.submit(job))
        future = pending[1]
        if future.done():
            with self._lock:
                if self._pending is pending:
                    self._pending = None
            if future.exception() is not None:
                return None, f"view search: indexing the map failed: {future.exception()}"
            return future.result(), ""
        done, total = self._progress
        return None, (f"view search: indexing the map's views ({done} of {total})" if total
                      else "view search: indexing the map's views (choosing viewpoints)")

    def _on_progress(self, done: int, total: int) -> None:
        self._progress = (done, total)

    def forget(self) -> None:
        """A new map: the index (and a build in progress, whose result is dropped) go."""
        with self._lock:
            self._index, self._pending = None, None
            self._generation += 1
