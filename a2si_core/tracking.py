"""Tracking for map mode, ROS-free: the motion model over the accepted poses (motion_model.py),
the TRACKING / LOST / SEARCHING state machine and the PnP seeding decision.

    cfg = TrackingConfig()
    tracker = Tracker(cfg)
    prior = tracker.prior(stamp_s)         # (4,4) T_cam_from_map predicted for the image, or None
    if tracker.wants_global_search:        # LOST (N rejections, or no pose yet) or SEARCHING
        tracker.begin_search()             # LOST -> SEARCHING; the node runs the global search
    ... register ...
    tracker.on_accepted(stamp_s, T)        # -> TRACKING
    tracker.on_rejected()                  # N consecutive ones while TRACKING -> LOST
    tracker.recovery_anchors()             # LOST: earlier accepted poses to register around
    tracker.relocalize()                   # the ~/relocalize service: -> SEARCHING
    tracker.seed(stamp_s, T)               # an external prior (initialpose): -> TRACKING
    pnp, how = seeded_pnp(pixels, points, K, pnp_cfg, prior, cfg)   # PnP, seeded if it agrees

Poses are ``T_cam_from_map`` (map points -> OpenCV camera frame, docs/ARCHITECTURE.md), as the
node publishes and ``localization.frustum_mask`` takes. Stamps are seconds (the image stamp,
e.g. ``stamp_ns * 1e-9``); ``Tracker.on_accepted`` restarts the motion model on a pose not newer
than its last (a restarted stream), whose stamps must otherwise increase.

The motion model (a constant body-frame twist over the last two accepted poses) and the SE(3)
exponential and logarithm are ``a2si_core.motion_model``'s.
"""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from a2si_core.config import PnPConfig
from a2si_core.motion_model import DEFAULT_MAX_VELOCITY_GAP_S, ConstantVelocityModel, check_pose
from a2si_core.pnp import PnPResult, reprojection_errors, solve_pnp

PRIOR_USES = ("seed", "hypothesis", "direct")    # TrackingConfig.prior_use


@dataclass(frozen=True)
class TrackingConfig:
    """Tracking, relocalization and PnP seeding settings (one comment per field)."""
    # Consecutive rejected frames while TRACKING before the state becomes LOST and a global
    # search is requested: at 30 Hz, 5 frames is ~0.17 s without a trusted pose.
    max_rejections: int = 5
    # Velocity is only estimated from two accepted poses at most this far apart (s), and only
    # extrapolated this far from the last one (further ahead the motion stops there): a
    # velocity over seconds says little about the camera's motion now. With a longer gap
    # between the two poses the model predicts the last pose (constant position).
    max_velocity_gap_s: float = DEFAULT_MAX_VELOCITY_GAP_S
    # A prior "agrees" with the frame's matches when at least this many correspondences
    # reproject within ``agree_reprojection_px`` at the prior pose ...
    agree_min_inliers: int = 30
    # ... and they are at least this share of all correspondences. The shipped model has
    # ~25 % inliers at its registered pose on the validation pairs: a prior with 10 % lies in
    # the basin the robust refit converges from.
    agree_min_inlier_ratio: float = 0.10
    # Reprojection threshold (network-input pixels, as the PnP config's
    # ``reprojection_error``) for counting a correspondence as agreeing with the prior.
    agree_reprojection_px: float = 4.0
    # RANSAC iterations when the prior agrees: a check that no better pose is nearby, started
    # from the prior (1/10 of the live preset's 1,000). Without an agreeing prior PnP runs its
    # configuration's full iterations (``pnp_seeding``'s ``full_iterations``). 0 = never seed:
    # the prior still sets the frame the cloud is registered in (Registrar.register).
    seeded_iterations: int = 100
    # What a prediction the matches do not agree with is used for (an agreeing one always
    # seeds PnP): "seed" - nothing, the frame runs as without a prior (full RANSAC and the
    # configuration's second, whole-image hypothesis); "hypothesis" - it competes with PnP's
    # pose as the second hypothesis instead of the whole-image one (each refined by guided
    # re-matching, the one the image features agree with best kept); "direct" - guided
    # re-matching starts from it without PnP, kept when the matches agree with the refined
    # pose by the thresholds above, else the frame runs as with "seed".
    prior_use: Literal["seed", "hypothesis", "direct"] = "seed"
    # Recovery: frames after LOST (by rejections) that are registered around an earlier
    # accepted pose (an "anchor", no velocity) before the global search; one anchor per
    # frame, in turn. 0 = straight to the global search. With the global search off the
    # recovery goes on until a pose is accepted. Why: a tracker is mostly lost near where it
    # last was, and in a map whose frame is not a camera frame the global search may not find
    # the camera at all (docs/experiments.md, 2026-12-24).
    recovery_frames: int = 10
    # Anchors: the newest accepted pose, then the newest at least ``recovery_spacing_s`` older
    # than the anchor before, up to this many: when tracking was lost after it followed one
    # wrong pose, the poses before that one are the right ones to return to.
    recovery_anchors: int = 3
    recovery_spacing_s: float = 0.5

    def __post_init__(self) -> None:
        if self.max_rejections < 1:
            raise ValueError(f"max_rejections must be >= 1, got {self.max_rejections}")
        if not self.max_velocity_gap_s > 0:
            raise ValueError(f"max_velocity_gap_s must be > 0, got {self.max_velocity_gap_s}")
        if self.agree_min_inliers < 0:
            raise ValueError(f"agree_min_inliers must be >= 0, got {self.agree_min_inliers}")
        if not 0.0 <= self.agree_min_inlier_ratio <= 1.0:
            raise ValueError(f"agree_min_inlier_ratio must lie in [0, 1], got "
                             f"{self.agree_min_inlier_ratio}")
        if not self.agree_reprojection_px > 0:
            raise ValueError(f"agree_reprojection_px must be > 0, got "
                             f"{self.agree_reprojection_px}")
        if self.seeded_iterations < 0:
            raise ValueError(f"seeded_iterations must be >= 0, got {self.seeded_iterations}")
        if self.prior_use not in PRIOR_USES:
            raise ValueError(f"prior_use must be one of {PRIOR_USES}, got {self.prior_use!r}")
        if self.recovery_frames < 0:
            raise ValueError(f"recovery_frames must be >= 0, got {self.recovery_frames}")
        if self.recovery_anchors < 1:
            raise ValueError(f"recovery_anchors must be >= 1, got {self.recovery_anchors}")
        if not self.recovery_spacing_s >= 0:
            raise ValueError(f"recovery_spacing_s must be >= 0, got {self.recovery_spacing_s}")


# ----------------------------------------------------------------------- state machine
class TrackingState(str, enum.Enum):
    """What the node reports in /diagnostics."""
    TRACKING = "TRACKING"      # a trusted recent pose: each frame is registered at the prediction
    LOST = "LOST"              # no trusted pose (none yet, or N rejections): a search is due
    SEARCHING = "SEARCHING"    # a global search has started (after LOST or on request)


class Tracker:
    """Motion model plus TRACKING / LOST / SEARCHING, and the anchors recovery starts from.

    Transitions: an accepted pose -> TRACKING (from any state); ``max_rejections`` consecutive
    rejections while TRACKING -> LOST (the motion model is reset: its prior led to them);
    ``begin_search`` LOST -> SEARCHING; ``relocalize`` (forced) -> SEARCHING from any state;
    ``seed`` (an external prior) -> TRACKING without the old velocity.
    While LOST, ``recovery_anchors`` offers earlier accepted poses to register around for
    ``cfg.recovery_frames`` frames (each rejection counts one) before the global search.
    Rejections while LOST or SEARCHING keep the state (the search goes on with the next frame).
    The first state is LOST: without any pose the first frame needs a global search.
    """

    def __init__(self, cfg: TrackingConfig | None = None):
        self.cfg = cfg or TrackingConfig()
        self.motion = ConstantVelocityModel(self.cfg.max_velocity_gap_s)
        self.state = TrackingState.LOST
        self.consecutive_rejections = 0
        self.recovery_tries = 0
        # (stamp s, T_cam_from_map) of the accepted poses, oldest first; kept while LOST (they
        # are the anchors), dropped by ``relocalize``, ``seed`` and a restarted clock
        self.history: list[tuple[float, np.ndarray]] = []

    @property
    def wants_global_search(self) -> bool:
        """True while there is no trusted pose to crop the map around."""
        return self.state is not TrackingState.TRACKING

    def prior(self, stamp_s: float) -> np.ndarray | None:
        """The predicted ``T_cam_from_map`` while TRACKING, else None."""
        if self.state is not TrackingState.TRACKING:
            return None
        return self.motion.predict(stamp_s)

    def anchors(self) -> list[tuple[float, np.ndarray]]:
        """Recovery anchors, newest first (``TrackingConfig.recovery_anchors``)."""
        out: list[tuple[float, np.ndarray]] = []
        for stamp, T in reversed(self.history):
            if len(out) == self.cfg.recovery_anchors:
                break
            if not out or out[-1][0] - stamp >= self.cfg.recovery_spacing_s:
                out.append((stamp, T))
        return out

    def recovery_anchors(self, unlimited: bool = False) -> list[tuple[float, np.ndarray]]:
        """While LOST: the (stamp, T_cam_from_map) anchors to register this image around,
        this image's turn first (one anchor per image, in turn; the others follow for a
        caller that finds the first one's crop empty); [] when not LOST, without anchors, or
        once ``recovery_frames`` images were rejected (never, with ``unlimited``: the caller
        has no global search to fall back to)."""
        if self.state is not TrackingState.LOST or self.cfg.recovery_frames == 0:
            return []
        anchors = self.anchors()
        if not anchors or (self.recovery_tries >= self.cfg.recovery_frames and not unlimited):
            return []
        k = self.recovery_tries % len(anchors)
        return anchors[k:] + anchors[:k]

    def on_accepted(self, stamp_s: float, T_cam_from_map: np.ndarray) -> TrackingState:
        """An accepted pose -> TRACKING. A pose not newer than the last one (the stream's clock
        restarted, or a seed applied at this very image's stamp) restarts the motion model:
        two such poses give no velocity, and the model's stamps must increase."""
        last = self.motion.last_stamp
        if last is not None and float(stamp_s) <= last:
            self.motion.reset()
        self.motion.update(stamp_s, T_cam_from_map)
        if self.history and float(stamp_s) <= self.history[-1][0]:
            self.history.clear()
        self.history.append((float(stamp_s), np.array(T_cam_from_map, dtype=np.float64)))
        # enough to find every anchor: spacing x anchors back, at most 100 poses
        horizon = self.cfg.recovery_spacing_s * self.cfg.recovery_anchors
        while len(self.history) > 100 or (len(self.history) > self.cfg.recovery_anchors
                                          and self.history[-1][0] - self.history[0][0] > horizon):
            self.history.pop(0)
        self.state = TrackingState.TRACKING
        self.consecutive_rejections = 0
        self.recovery_tries = 0
        return self.state

    def on_rejected(self) -> TrackingState:
        """A frame got no accepted pose (not registered, or rejected by the node's checks)."""
        self.consecutive_rejections += 1
        if self.state is TrackingState.LOST:
            self.recovery_tries += 1
        if (self.state is TrackingState.TRACKING
                and self.consecutive_rejections >= self.cfg.max_rejections):
            self.lose()
        return self.state

    def lose(self) -> TrackingState:
        """TRACKING -> LOST now (``max_rejections`` reached, or a prediction that sees none of
        the map): the motion model is reset, its prior led here; the anchors stay."""
        if self.state is TrackingState.TRACKING:
            self.state = TrackingState.LOST
            self.motion.reset()
            self.recovery_tries = 0
        return self.state

    def begin_search(self) -> TrackingState:
        """The node starts the global search it was asked for: LOST -> SEARCHING."""
        if self.state is TrackingState.TRACKING:
            raise ValueError("begin_search while TRACKING: no search was requested; "
                             "relocalize() forces one")
        self.state = TrackingState.SEARCHING
        return self.state

    def seed(self, stamp_s: float, T_cam_from_map: np.ndarray) -> TrackingState:
        """An external prior (e.g. RViz's initialpose): a re-initialisation, so the velocity
        and the anchors of the poses before it are dropped, and tracking starts from it."""
        self.motion.reset()
        self.history.clear()
        return self.on_accepted(stamp_s, T_cam_from_map)

    def relocalize(self) -> TrackingState:
        """Forced relocalization (the ``~/relocalize`` service): drop the motion model and the
        anchors, and search globally from the next frame on."""
        self.motion.reset()
        self.history.clear()
        self.state = TrackingState.SEARCHING
        self.consecutive_rejections = 0
        self.recovery_tries = 0
        return self.state


# ------------------------------------------------------------------------- PnP seeding
@dataclass(frozen=True)
class PnPSeeding:
    """How to run PnP for one frame."""
    iterations: int            # RANSAC iterations
    use_prior: bool            # seed PnP with the prior pose: a RANSAC hypothesis to beat and
                               # the robust refit's start when RANSAC finds nothing better
    reason: str                # why, for logs and diagnostics


def prior_agreement(T_prior: np.ndarray, pixels: np.ndarray, points: np.ndarray,
                    K: np.ndarray, threshold_px: float) -> int:
    """How many correspondences reproject within ``threshold_px`` at the prior pose.

    Args:
        T_prior: (4,4) predicted ``T_cam_from_cloud``.
        pixels: (M,2) (u, v) at the resolution ``K`` is for (the network's, for PnP).
        points: (M,3) cloud points.
        K: (3,3) intrinsics.
        threshold_px: reprojection threshold in pixels.
    Returns:
        the number of agreeing correspondences (points behind the camera never agree:
        their error is inf).
    """
    T_prior = check_pose(T_prior)
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pixels) != len(points):
        raise ValueError(f"pixels and points differ in length: {len(pixels)} != {len(points)}")
    if len(points) == 0:
        return 0
    errors = reprojection_errors(pixels, points, K, cv2.Rodrigues(T_prior[:3, :3])[0],
                                 T_prior[:3, 3])
    return int(np.count_nonzero(errors < threshold_px))


def agrees(num_agreeing: int, num_correspondences: int, cfg: TrackingConfig) -> bool:
    """Whether a pose with ``num_agreeing`` of ``num_correspondences`` correspondences within
    ``cfg.agree_reprojection_px`` is one the frame's matches agree with (both thresholds)."""
    ratio = num_agreeing / num_correspondences if num_correspondences else 0.0
    return num_agreeing >= cfg.agree_min_inliers and ratio >= cfg.agree_min_inlier_ratio


def pnp_seeding(prior_inliers: int | None, num_correspondences: int, cfg: TrackingConfig,
                full_iterations: int) -> PnPSeeding:
    """The seeding policy, a pure function: a prior the matches agree with (``prior_inliers``
    from ``prior_agreement``, None without a prior) seeds PnP and cuts RANSAC to
    ``seeded_iterations`` (never more than ``full_iterations``); otherwise full RANSAC from
    scratch, ``full_iterations`` (the PnP configuration's)."""
    if num_correspondences < 0:
        raise ValueError(f"num_correspondences must be >= 0, got {num_correspondences}")
    if full_iterations < 1:
        raise ValueError(f"full_iterations must be >= 1, got {full_iterations}")
    if prior_inliers is None:
        return PnPSeeding(full_iterations, False, "no prior")
    if cfg.seeded_iterations == 0:
        return PnPSeeding(full_iterations, False, "seeding off")
    if not 0 <= prior_inliers <= num_correspondences:
        raise ValueError(f"prior_inliers must lie in [0, {num_correspondences}], got "
                         f"{prior_inliers}")
    ratio = prior_inliers / num_correspondences if num_correspondences else 0.0
    if agrees(prior_inliers, num_correspondences, cfg):
        return PnPSeeding(min(cfg.seeded_iterations, full_iterations), True,
                          f"prior agrees: {prior_inliers} inliers ({ratio:.0%})")
    return PnPSeeding(full_iterations, False,
                      f"prior disagrees: {prior_inliers} inliers ({ratio:.0%})")


def seeded_pnp(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, pnp_cfg: PnPConfig,
               prior: np.ndarray | None, cfg: TrackingConfig) -> tuple[PnPResult, PnPSeeding]:
    """PnP with the seeding policy: ``prior_agreement`` of the correspondences with ``prior``
    decides (``pnp_seeding``) between ``cfg.seeded_iterations`` RANSAC iterations seeded with
    the prior and ``pnp_cfg``'s full RANSAC, which is then exactly ``solve_pnp`` without a
    prior. ``pixels`` / ``K`` at the network's resolution (``pnp_cfg.reprojection_error``'s)."""
    agreeing = (None if prior is None else
                prior_agreement(prior, pixels, points, K, cfg.agree_reprojection_px))
    seeding = pnp_seeding(agreeing, len(pixels), cfg, pnp_cfg.iterations)
    if not seeding.use_prior:
        return solve_pnp(pixels, points, K, pnp_cfg), seeding
    fewer = dataclasses.replace(pnp_cfg, iterations=seeding.iterations)
    return solve_pnp(pixels, points, K, fewer, seed=prior), seeding
