"""Map-mode tracking between network registrations: map points followed by optical flow.

Why: one registration by the network costs ~0.5 s on a 2-core CPU, a camera delivers an image
every 33-100 ms. Once a pose is accepted, the map points it sees are known in 3-D (the map's)
and in 2-D (where the pose projects them); pyramidal Lucas-Kanade follows those pixels into
the next image in a few milliseconds, and PnP over the followed 2-D / fixed 3-D pairs is the
next pose. No depth image is used and the 3-D side is the map's. When the tracks run low,
new ones are anchored at the flow's own pose; when the flow gives no pose (too few tracks
followed, or too few PnP inliers), the network registers the image and anchors the tracks
anew. A pose is therefore as good as the registration that anchored its tracks: on the
tune rooms the flow held a good anchor's accuracy (1-5 cm) over all 50 images (5 s) of a
room, and kept a bad one's error as well (docs/experiments.md, 2026-12-24 third session);
``AnchorCorrection`` estimates that error from later registrations of flow-posed images
(a2si_core.map_flow runs them).

    flow = FlowTracker(FlowConfig(enabled=True))
    res = flow.track(gray, K, prior)          # RegistrationResult of the flow's PnP, or None
    flow.anchor(gray, K, T, points, crop)     # after an accepted pose of this image

Tracks are (pixel in the last image, map point). ``anchor`` adds, at an accepted pose, the
points it is given (a registration's inliers) and map points at image corners, each at the
pixel the pose projects it to, and keeps the tracks already followed into this image that the
pose agrees with. Poses are ``T_cam_from_map``; pixels are in the image's own coordinates and
``K`` (not the network's).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from a2si_core.config import PnPConfig
from a2si_core.geometry import invert_transform, make_transform, project, transform_points
from a2si_core.pnp import reprojection_errors, solve_pnp
from a2si_core.registrar import RegistrationResult


@dataclass(frozen=True)
class FlowConfig:
    """Optical-flow tracking settings (one comment per field); pixels are the camera image's."""
    # Follow the map points between registrations; False = every image is registered by
    # the network.
    enabled: bool = False
    # While the flow gives poses, one image in this many is also registered by the network,
    # and the anchor's error is estimated from those registrations (``AnchorCorrection``);
    # 0 = never (the flow keeps the error of the registration that anchored it).
    check_interval: int = 10
    # Registrations the correction is estimated from (the newest; the anchoring one counts).
    correction_samples: int = 10
    # Registrations whose cameras lie within this distance (m) of each other agree; the
    # correction needs this many that agree (the anchor counts as one).
    correction_radius: float = 0.2
    correction_support: int = 2
    # PnP inliers the flow's pose needs; fewer -> the image is registered by the network.
    min_inliers: int = 20
    # Reprojection threshold of the flow's PnP and of the agreement test in ``anchor`` (px).
    # Lucas-Kanade is sub-pixel; 3 px leaves room for the map's voxelised points.
    reprojection_px: float = 3.0
    # RANSAC iterations of the flow's PnP (seeded with the prediction: a check, not a search).
    iterations: int = 100
    # Lucas-Kanade window side (px) and pyramid levels: at 10 Hz a hand-held or robot camera
    # turning moves the image by tens of pixels between images, which four levels (x8) of a
    # 31 px window follow (on the tune rooms three levels of 21 px lost half the tracks).
    window: int = 31
    levels: int = 4
    # Start Lucas-Kanade where the predicted pose (the motion model's) moves each track from
    # the pose of the last image, instead of where the track was: after a slow registration
    # the next image the flow sees can be half a second later, farther than the pyramid
    # follows (docs/experiments.md, 2026-12-25); False = from where it was.
    predict: bool = True
    # A track whose backward flow returns farther than this from where it started is dropped
    # (occluded, or on a surface too plain to follow).
    max_forward_backward_px: float = 1.0
    # Map points added at image corners (Shi-Tomasi) by each anchor, besides the registration's
    # inliers: corners are what Lucas-Kanade follows best; 0 = the inliers alone.
    corners: int = 300
    # Fewer tracks than this after a flow pose: the flow anchors new ones at that pose (map
    # points at corners), so it does not run out as the view moves on.
    min_tracks: int = 100
    # Most tracks kept (the oldest go first).
    max_tracks: int = 1000
    # A point is visible when it is within this many metres of the nearest depth projected
    # into its block of ``visibility_block`` px (a coarse z-buffer): a map crop also holds
    # surfaces the camera cannot see.
    visibility_margin: float = 0.1
    visibility_block: int = 8

    def __post_init__(self) -> None:
        for name in ("corners", "check_interval"):
            if getattr(self, name) < 0:
                raise ValueError(f"flow {name} must be >= 0, got {getattr(self, name)}")
        if not self.correction_radius > 0:
            raise ValueError(f"flow correction_radius must be > 0, got {self.correction_radius}")
        for name in ("min_inliers", "iterations", "levels", "max_tracks", "visibility_block",
                     "min_tracks", "correction_samples", "correction_support"):
            if getattr(self, name) < 1:
                raise ValueError(f"flow {name} must be >= 1, got {getattr(self, name)}")
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"flow window must be an odd number >= 3, got {self.window}")
        for name in ("reprojection_px", "max_forward_backward_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"flow {name} must be > 0, got {getattr(self, name)}")
        if self.visibility_margin < 0:
            raise ValueError(f"flow visibility_margin must be >= 0, got {self.visibility_margin}")


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 of an HxW or HxWx3 RGB uint8 image (what the Registrar accepts)."""
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


# A predicted start needs the track's point this far in front of both cameras (m).
_MIN_PREDICTED_DEPTH_M = 0.05
# When the predicted starts keep fewer than this share of the tracks, the tracks are also
# followed from where they were, and the start that keeps more is used.
_PREDICTED_KEPT = 0.5


class FlowTracker:
    """Tracks of map points through the images, and the pose PnP gives over them."""

    def __init__(self, cfg: FlowConfig | None = None):
        self.cfg = cfg or FlowConfig()
        self.reset()

    def reset(self) -> None:
        """No tracks: the next pose must come from a registration (``anchor``)."""
        self.gray: np.ndarray | None = None
        self.pixels = np.zeros((0, 2), np.float32)     # (T, 2) in ``gray``
        self.points = np.zeros((0, 3), np.float64)     # (T, 3) map frame
        self.born = np.zeros(0, np.int64)              # anchor count at which each was added
        self.anchors = 0
        self.T: np.ndarray | None = None               # T_cam_from_map of ``gray``'s tracks

    @property
    def active(self) -> bool:
        """Whether there are tracks to follow into the next image."""
        return self.gray is not None and len(self.points) >= self.cfg.min_inliers

    def track(self, gray: np.ndarray, K: np.ndarray, prior: np.ndarray | None):
        """Follow the tracks into ``gray`` and solve PnP over them.

        Args:
            gray: (H, W) uint8, the next image (the size of the last one).
            K: (3, 3) its intrinsics.
            prior: (4, 4) predicted ``T_cam_from_map`` seeding the PnP, or None.
        Returns:
            a registered ``RegistrationResult`` (pixels / points: the followed tracks; inliers:
            PnP's), or None when the flow cannot give a pose (too few tracks followed, or too
            few PnP inliers): the caller registers the image instead. Either way the tracks
            now live in ``gray``: the outliers are dropped, and with None all of them.
        """
        t0 = time.perf_counter()
        if not self.active:
            return None
        if gray.shape != self.gray.shape:
            self.reset()     # another camera size: the old pixels mean nothing in it
            return None
        cfg = self.cfg
        lk = dict(winSize=(cfg.window, cfg.window), maxLevel=cfg.levels - 1,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        start = self._predicted(K, prior) if cfg.predict and prior is not None else None
        nxt, good = self._follow(gray, start, lk)
        if start is not None and good.sum() < _PREDICTED_KEPT * len(good):
            # the prediction may be wrong (the camera stopped, or its velocity spans a
            # correction of the pose): from where the tracks were as well, the better kept
            plain = self._follow(gray, None, lk)
            if plain[1].sum() > good.sum():
                nxt, good = plain
        self._keep(good, nxt)
        self.gray = gray
        pnp_cfg = PnPConfig(iterations=cfg.iterations, reprojection_error=cfg.reprojection_px,
                            min_inliers=cfg.min_inliers, refine="cauchy",
                            refine_scale=cfg.reprojection_px)
        pixels = self.pixels.astype(np.float64)
        pnp = solve_pnp(pixels, self.points, K, pnp_cfg, seed=prior)
        ms = 1000.0 * (time.perf_counter() - t0)
        if not pnp.registered:
            self.reset()
            return None
        self.T = pnp.T_cam_from_cloud
        res = RegistrationResult(
            registered=True, T_cam_from_cloud=pnp.T_cam_from_cloud, pixels=pixels,
            points=self.points.copy(), scores=np.ones(len(pixels)), inliers=pnp.inliers,
            num_inliers=pnp.num_inliers, inlier_ratio=pnp.num_inliers / len(pixels),
            timings_ms={"flow": ms, "total": ms}, pnp_iterations=cfg.iterations,
            pnp_seeding=f"optical flow: {pnp.num_inliers} of {len(pixels)} tracks")
        self._keep(pnp.inliers, self.pixels)
        return res

    def anchor(self, gray: np.ndarray, K: np.ndarray, T_cam_from_map: np.ndarray,
               points: np.ndarray, crop: np.ndarray | None = None) -> int:
        """Re-anchor the tracks at an accepted pose of ``gray``; returns the track count.

        Args:
            gray: (H, W) uint8, the image the pose was accepted for.
            K: (3, 3) its intrinsics.
            T_cam_from_map: (4, 4) the accepted pose.
            points: (M, 3) map points the pose's registration matched (its inliers).
            crop: optional (N, 3) map points in view (for ``cfg.corners``, and the z-buffer
                that decides which points are visible); None = ``points`` alone.
        """
        cfg = self.cfg
        T = np.asarray(T_cam_from_map, np.float64)
        if self.gray is not None and self.gray.shape == gray.shape and len(self.points):
            # tracks followed into this image (by ``track``) that the accepted pose agrees with
            rvec = cv2.Rodrigues(T[:3, :3])[0]
            agree = reprojection_errors(self.pixels.astype(np.float64), self.points, K, rvec,
                                        T[:3, 3]) < cfg.reprojection_px
            self._keep(agree, self.pixels)
        else:
            self.reset()
        self.anchors += 1
        depth_points = np.asarray(points if crop is None else crop, np.float64).reshape(-1, 3)
        zbuffer = _ZBuffer(T, K, gray.shape, depth_points, cfg)
        new = [np.asarray(points, np.float64).reshape(-1, 3)]
        if cfg.corners and crop is not None and len(crop):
            new.append(zbuffer.points_at(_corners(gray, self.pixels, cfg)))
        new_points = np.concatenate(new)
        uv, visible = zbuffer.visible(new_points)
        self.pixels = np.concatenate([self.pixels, uv[visible].astype(np.float32)])
        self.points = np.concatenate([self.points, new_points[visible]])
        self.born = np.concatenate([self.born, np.full(int(visible.sum()), self.anchors)])
        if len(self.points) > cfg.max_tracks:     # the oldest go first
            order = np.argsort(-self.born, kind="stable")[:cfg.max_tracks]
            keep = np.zeros(len(self.points), bool)
            keep[order] = True
            self._keep(keep, self.pixels)
        self.gray = gray
        self.T = T
        return len(self.points)

    def _follow(self, gray: np.ndarray, start: np.ndarray | None, lk: dict
                ) -> tuple[np.ndarray, np.ndarray]:
        """Lucas-Kanade from ``self.gray`` into ``gray``, each track started at ``start``
        ((T, 2); None = where it is): (T, 2) its pixels there, (T,) whether it was followed
        (forward and back within ``max_forward_backward_px``, inside the image)."""
        # (started where the track is, this is plain Lucas-Kanade: the same pixels bit for
        # bit.) The backward flow starts as far back as the forward one started ahead, so
        # that the forward-backward check tests the flow, not the prediction.
        start = self.pixels if start is None else start
        nxt, ok, _ = cv2.calcOpticalFlowPyrLK(self.gray, gray, self.pixels.reshape(-1, 1, 2),
                                              start.reshape(-1, 1, 2).copy(),
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        back_start = nxt.reshape(-1, 2) - (start - self.pixels)
        back, ok_back, _ = cv2.calcOpticalFlowPyrLK(
            gray, self.gray, nxt, back_start.astype(np.float32).reshape(-1, 1, 2),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        nxt, back = nxt.reshape(-1, 2), back.reshape(-1, 2)
        height, width = gray.shape
        good = (ok.ravel() == 1) & (ok_back.ravel() == 1)
        good &= np.linalg.norm(back - self.pixels, axis=1) <= self.cfg.max_forward_backward_px
        good &= (nxt[:, 0] >= 0) & (nxt[:, 0] <= width - 1) & (nxt[:, 1] >= 0) & \
                (nxt[:, 1] <= height - 1)
        return nxt, good

    def _predicted(self, K: np.ndarray, prior: np.ndarray) -> np.ndarray | None:
        """(T, 2) float32: each track moved by how ``prior`` projects its point against how
        the last image's pose ``self.T`` did (a point behind either camera stays where it
        was); None before any pose."""
        if self.T is None:
            return None
        (uv_prior, z_prior), (uv_last, z_last) = (project(K, transform_points(T, self.points))
                                                  for T in (prior, self.T))
        ok = (z_prior > _MIN_PREDICTED_DEPTH_M) & (z_last > _MIN_PREDICTED_DEPTH_M)
        start = self.pixels.astype(np.float64)
        start[ok] += uv_prior[ok] - uv_last[ok]
        return start.astype(np.float32)

    def _keep(self, mask: np.ndarray, pixels: np.ndarray) -> None:
        self.pixels = np.asarray(pixels, np.float32)[mask]
        self.points, self.born = self.points[mask], self.born[mask]


class AnchorCorrection:
    """The error of the flow's anchor, estimated robustly from later registrations.

    The flow's pose ``T_flow`` keeps the error of the registration that anchored its tracks:
    the tracks were placed where that pose projects the map points, so what the flow follows
    is the map moved by that error, ``T_true ~ T_flow @ D`` with one map-frame transform D.
    Each registration of a flow-posed image is a sample ``D_k = inv(T_flow) @ T_reg``; the
    anchoring registration itself is the sample identity. A sample's support is the number
    of samples (itself included) whose corrected camera lies within ``correction_radius`` of
    its own at the current flow pose; the estimate is the average of the best-supported
    sample's neighbours (the anchor's on a tie, the newest estimate while none has
    ``correction_support``), so a single registration, right or wrong, never moves the pose.
    """

    def __init__(self, cfg: FlowConfig):
        self.cfg = cfg
        self.reset()

    def reset(self, D: np.ndarray | None = None) -> None:
        """A new anchor: its registration is the only sample (identity), or ``D``, a
        correction known on its own (an alignment to the map's colours)."""
        D = np.eye(4) if D is None else np.asarray(D, np.float64)
        self.samples: list[np.ndarray] = [D]
        self.current = D

    def add(self, T_flow: np.ndarray, T_registered: np.ndarray) -> None:
        """A registration ``T_registered`` of an image the flow posed at ``T_flow``."""
        self.samples.append(invert_transform(T_flow) @ T_registered)
        del self.samples[:-self.cfg.correction_samples]

    def estimate(self, T_flow: np.ndarray) -> tuple[np.ndarray, int]:
        """(D (4, 4), the support it has; 0 = no sample has enough, D is the last estimate)
        at the flow pose ``T_flow``."""
        poses = np.stack([T_flow @ D for D in self.samples])              # (S, 4, 4)
        centres = -np.einsum("sji,sj->si", poses[:, :3, :3], poses[:, :3, 3])   # -R^T t
        near = np.linalg.norm(centres[:, None] - centres[None], axis=2) <= self.cfg.correction_radius
        best = int(np.argmax(near.sum(1)))         # the first of equals: the oldest
        if near[best].sum() < self.cfg.correction_support:
            return self.current, 0
        # the average of its neighbours: rotation by the chordal mean (SVD of the summed
        # rotations), camera centre by the mean
        U, _, Vt = np.linalg.svd(poses[near[best], :3, :3].sum(0))
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        mean = make_transform(R, -R @ centres[near[best]].mean(0))
        self.current = invert_transform(T_flow) @ mean
        return self.current, int(near[best].sum())


class _ZBuffer:
    """The nearest depth per block of pixels of a point set seen at one pose."""

    def __init__(self, T: np.ndarray, K: np.ndarray, shape: tuple, points: np.ndarray,
                 cfg: FlowConfig):
        self.T, self.K, self.cfg = T, K, cfg
        self.height, self.width = shape[:2]
        self.blocks_x = -(-self.width // cfg.visibility_block)
        blocks_y = -(-self.height // cfg.visibility_block)
        self.nearest = np.full(self.blocks_x * blocks_y, np.inf)
        uv, z, inside = self._project(points)
        np.minimum.at(self.nearest, self._block(uv[inside]), z[inside])

    def _project(self, points: np.ndarray):
        uv, z = project(self.K, transform_points(self.T, points))
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= self.width - 1) & \
                 (uv[:, 1] >= 0) & (uv[:, 1] <= self.height - 1)
        return uv, z, inside

    def _block(self, uv: np.ndarray) -> np.ndarray:
        b = self.cfg.visibility_block
        return (uv[:, 1] // b).astype(np.int64) * self.blocks_x + (uv[:, 0] // b).astype(np.int64)

    def visible(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((M, 2) pixels, (M,) bool: in the image and not behind the nearest surface)."""
        uv, z, inside = self._project(points)
        ok = inside.copy()
        ids = self._block(uv[inside])
        ok[inside] = z[inside] <= self.nearest[ids] + self.cfg.visibility_margin
        return uv, ok

    def points_at(self, pixels: np.ndarray) -> np.ndarray:
        """(K, 3) map-frame points on the rays of ``pixels`` at their block's nearest depth,
        for the pixels whose 3 x 3 blocks around hold a surface (finite depths spreading
        less than ``_SMOOTH`` of it): at an occluding edge the nearest depth may be the other
        surface's, and a corner there is followed on one surface while placed on the other."""
        if not len(pixels):
            return np.zeros((0, 3))
        b = self.cfg.visibility_block
        grid = self.nearest.reshape(-1, self.blocks_x)
        padded = np.pad(grid, 1, constant_values=np.inf)
        row, col = (pixels[:, 1] // b).astype(np.int64), (pixels[:, 0] // b).astype(np.int64)
        around = np.stack([padded[row + dy, col + dx] for dy in range(3) for dx in range(3)])
        depth = grid[row, col]
        finite = np.isfinite(around)
        spread = (np.where(finite, around, -np.inf).max(0) - np.where(finite, around, np.inf).min(0))
        ok = np.isfinite(depth) & (finite.sum(0) >= 5) & (spread < _SMOOTH * depth)
        rays = np.c_[pixels[ok], np.ones(int(ok.sum()))] @ np.linalg.inv(self.K).T
        cam = rays * depth[ok, None]
        R, t = self.T[:3, :3], self.T[:3, 3]
        return (cam - t) @ R                     # camera -> map: R^T (x - t)


# A corner's 3 x 3 blocks must hold depths within this share of its own (a slanted floor at
# 2 m seen 30 deg from grazing spans ~7 %; an occluding edge usually far more).
_SMOOTH = 0.1


def _corners(gray: np.ndarray, existing: np.ndarray, cfg: FlowConfig) -> np.ndarray:
    """(K, 2) Shi-Tomasi corners of ``gray`` at least a window from every existing track."""
    mask = np.full(gray.shape, 255, np.uint8)
    for u, v in np.asarray(existing, np.float64):
        cv2.circle(mask, (int(round(u)), int(round(v))), cfg.window // 2, 0, -1)
    found = cv2.goodFeaturesToTrack(gray, maxCorners=cfg.corners, qualityLevel=0.01,
                                    minDistance=cfg.window // 2, mask=mask)
    return np.zeros((0, 2)) if found is None else found.reshape(-1, 2).astype(np.float64)
