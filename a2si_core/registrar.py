"""The inference API: ``Registrar`` turns (image, K, cloud) into ``T_cam_from_cloud``.

    reg = Registrar.from_checkpoint()                  # shipped weights (random + warning if absent)
    reg = Registrar.from_config(make_config("live", "M8"), device="cpu")
    res = reg.register(image, K, points)               # RegistrationResult

Stages (``res.timings_ms``): "preprocess" (validation, grayscale, resize), "point_pyramid"
(voxelising and neighbour search, numpy/scipy), the model's "image_backbone", "phase",
"point_backbone", "patches", "agents", "interaction", "heads", "coarse_matching",
"fine_matching", then "pnp", "global" (the global matches and their PnP, with
``pnp.global_hypothesis`` only), "guided" (guided re-matching of every hypothesis, with
``pnp.guided`` only), "verify" (their dense agreement, with ``pnp.global_hypothesis`` or
``tracking.prior_use="hypothesis"``), "direct" (guided re-matching from the prior, with
``tracking.prior_use="direct"``), "view" (the view step, ``cfg.view`` with a coloured cloud;
the image's keypoints are found on a worker thread beside the network and the first
rendering) and "total" (wall time of the whole call). The point pyramid is built on a worker thread while
the image backbone runs, so on a multi-core machine "point_pyramid" overlaps
"image_backbone"/"phase" and the stages sum to more than "total".
Pixels come back in the caller's
image coordinates: the network works at ``cfg.image_size`` with K scaled to it, and PnP runs
there (its threshold is in network pixels), so only the reported pixels are mapped back.

Input that cannot be registered at all raises ``InputError`` (a ``ValueError``) naming the
problem: wrong shapes or dtypes, a singular K, an image below the coarse patch grid, a cloud
whose coordinates lie beyond ``MAX_COORDINATE_M``. Input that is well formed but degenerate is
a normal unregistered result with its own reason: a cloud too small for the point backbone
(fewer than two points at some pyramid level), too few matches or inliers. Points far outside
the cloud's bulk (``localization.far_outliers``) are dropped and counted, as NaN rows are.
``min_inliers`` holds after every pose step: a guided re-matching that leaves fewer inliers
unregisters the pair rather than reporting a pose its correspondences do not support.

The pose steps after the network (PnP, its seeding by a prior, the second hypothesis,
guided re-matching and the choice between hypotheses) are ``a2si_core.pose_solver``'s; the
settings are ``cfg.pnp`` and ``Registrar.tracking``, read on every call, and
``res.pnp_iterations`` / ``res.pnp_seeding`` say how PnP ran. With ``register(..., prior=T)``
(map-mode tracking) the cloud is registered in T's camera frame, the frame every training
cloud had, and the pose and points are mapped back to the cloud's frame. Then, for a
coloured cloud with ``cfg.view.enabled`` (or ``register(view_match=True)``), the view step
(``a2si_core.view_matching``) renders the cloud from that frame, then from the network's
pose, and its pose replaces the network's when it has ``view.min_inliers`` inliers
(``res.pose_source``); the correspondences returned stay the network's. With ``view_first``
(the node) the prior's rendering comes before the network, and a prior widened by an
/initialpose's covariance (``view_widen``) is rendered once more on a wider canvas before
the network runs.

Over 400 lines on purpose: one concept, the inference call; its docstrings are a quarter of
it, and the view step's glue (~70 lines) belongs here because it works in the frames and the
result type of ``register``.
"""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from a2si_core.checkpoint import load_model
from a2si_core.config import INFERENCE_SECTIONS, ModelConfig
from a2si_core.geometry import invert_transform, is_rigid, transform_points
from a2si_core.localization import MAX_COORDINATE_M, SearchOutcome, far_outliers, global_search
from a2si_core.model.a2si import (A2SI, ModelInputs, finest_grid, prepare_image, validate_colors,
                                  validate_pair)
from a2si_core.model.point_backbone import build_point_pyramid
from a2si_core.pose_solver import PoseSolver
from a2si_core.tracking import TrackingConfig
from a2si_core.view_matching import ViewMatch, ViewMatcher, content_digest, ring_viewpoints

log = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "a2si_live.pt"


class InputError(ValueError):
    """Input ``Registrar.register`` refuses: the caller's data, not a failure of the model."""


@dataclass
class RegistrationResult:
    """One registration. M = number of fine correspondences given to PnP."""
    registered: bool                 # False is a normal outcome; ``reason`` says why
    T_cam_from_cloud: np.ndarray     # (4, 4) float64; identity unless registered
    pixels: np.ndarray               # (M, 2) float64 (u, v), original image coordinates
    points: np.ndarray               # (M, 3) float64, cloud frame
    scores: np.ndarray               # (M,) float64 match similarity
    inliers: np.ndarray              # (M,) bool PnP inliers
    num_inliers: int
    inlier_ratio: float              # num_inliers / M (0 when M = 0)
    timings_ms: dict[str, float] = field(default_factory=dict)
    reason: str = ""                 # "" when registered
    num_invalid_points: int = 0      # NaN/Inf rows removed from the input cloud
    num_outlier_points: int = 0      # far outliers removed (localization.far_outliers)
    pnp_iterations: int = 0          # RANSAC iterations run (fewer when a prior agreed)
    pnp_seeding: str = ""            # the seeding decision ("no prior", "prior agrees: ...")
    # "network", or "view": the pose is the view step's (``cfg.view``, a2si_core/view_matching),
    # whose PnP inliers are ``view_inliers``; pixels/points/inliers stay the network's matches.
    pose_source: str = "network"
    view_inliers: int = 0

    @classmethod
    def without_matches(cls, registered: bool, T_cam_from_cloud: np.ndarray,
                        **fields) -> "RegistrationResult":
        """A result with no correspondences (M = 0): an unregistered one, or a pose that came
        from elsewhere (an alignment, a trusted initial pose); ``fields`` as above."""
        return cls(registered, np.asarray(T_cam_from_cloud, np.float64), np.zeros((0, 2)),
                   np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool), 0, 0.0, **fields)


@dataclass
class ImageCache:
    """The image branch's output for one image, kept for the next ``register`` call of the same
    image and K: a global search registers one camera image against every map crop, and the
    image backbone and phase map (~60-70 ms per call here) do not depend on the cloud. Make
    one per image and pass it to each of that image's calls; a call with another image or K
    (compared by content) recomputes and replaces it, so a stale cache is never used."""
    key: bytes | None = None
    value: tuple | None = None       # (network image, K_net, scale, image features)


class Registrar:
    """A model plus its config on one device; ``register`` is thread-compatible, not reentrant."""

    def __init__(self, model: A2SI, cfg: ModelConfig, device: str | torch.device = "cpu",
                 metadata: dict | None = None):
        """``cfg`` may differ from ``model.cfg`` in its matching, PnP and view settings only."""
        diffs = [d for d in model.cfg.diff(cfg) if not d.startswith(INFERENCE_SECTIONS)]
        if diffs:
            raise ValueError("config does not match the model's: " + "; ".join(diffs))
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.cfg = cfg
        self.metadata = dict(metadata or {})
        # thresholds of the PnP seeding with a prior (register's ``prior``); read on every call
        self.tracking = TrackingConfig()
        # numpy/scipy release the GIL: the pyramid really runs beside the image backbone.
        self._pyramid_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="a2si-pyramid")
        # refines one of two pose hypotheses beside the other (pose_solver.PoseSolver)
        self._hypothesis_pool = ThreadPoolExecutor(max_workers=1,
                                                   thread_name_prefix="a2si-hypothesis")
        # the view step's pretrained networks, loaded on its first use (cfg.view), and the
        # thread that finds the camera image's keypoints beside the network
        self._view_matcher: ViewMatcher | None = None
        self._view_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="a2si-view")

    @property
    def min_image_size(self) -> tuple[int, int]:
        """(rows, cols): smaller images are refused (the densest coarse patch grid)."""
        return finest_grid(self.cfg)

    @classmethod
    def from_config(cls, cfg: ModelConfig, device: str | torch.device = "cpu",
                    seed: int = 0) -> "Registrar":
        """Random weights (seeded, without touching the global RNG): for tests and benchmarks."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = A2SI(cfg)
        return cls(model, cfg, device, {"weights": "random", "seed": seed})

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike | None = None,
                        device: str | torch.device = "cpu",
                        cfg: ModelConfig | None = None) -> "Registrar":
        """Load a checkpoint; ``path=None`` -> the shipped ``a2si_core/weights/a2si_live.pt``.

        Without a shipped file, falls back to random ``live``/M8 weights (or ``cfg``'s) with a
        logged warning, so the pipeline still runs. ``cfg``, when given, must agree with the
        checkpoint's weight-shaping sections (the error lists the differences); its matching
        and PnP settings override the stored ones.
        """
        if path is None:
            if not DEFAULT_CHECKPOINT.is_file():
                from a2si_core.config import make_config
                log.warning("no shipped checkpoint at %s: using RANDOM weights; registrations "
                            "will be meaningless until a trained checkpoint is given",
                            DEFAULT_CHECKPOINT)
                return cls.from_config(cfg or make_config("live", "M8"), device)
            path = DEFAULT_CHECKPOINT
        model, ckpt = load_model(path, cfg, device)
        return cls(model, ckpt.config, device, {**ckpt.metadata, "checkpoint": str(path)})

    # ----------------------------------------------------------------------------------------

    def register(self, image: np.ndarray, K: np.ndarray, points: np.ndarray,
                 colors: np.ndarray | None = None, prior: np.ndarray | None = None,
                 global_hypothesis: bool | None = None,
                 image_cache: ImageCache | None = None,
                 view_match: bool | None = None, view_first: bool = False,
                 view_spacing: float | None = None, view_widen: float = 0.0
                 ) -> RegistrationResult:
        """Estimate ``T_cam_from_cloud`` for one image and one cloud.

        Args:
            image: HxWx3 uint8 RGB or HxW uint8, any size (resized internally, K scaled).
            K: (3, 3) intrinsics of ``image``.
            points: (N, 3) float32/float64 cloud; NaN/Inf rows and far outliers are removed
                and counted.
            colors: optional (N, 3) RGB per point, uint8 or float in [0, 1]; the rows removed
                from ``points`` are removed here too. Used by ``point.use_color`` models only
                (validated either way).
            prior: optional (4, 4) predicted ``T_cam_from_cloud`` (e.g. the motion model's):
                the cloud is registered in this camera's frame (the frame of the model's
                training clouds; the result is in the cloud's), and it seeds PnP when the
                matches agree with it (module docstring); None = the cloud's own frame and
                full RANSAC.
            global_hypothesis: run the second, whole-image hypothesis (module docstring) for
                this call; None = ``cfg.pnp.global_hypothesis``. A search over many map crops
                turns it off: each crop is already a hypothesis, and it would multiply the
                search's cost.
            image_cache: optional ``ImageCache`` of this image: its image features are used
                when it holds this image and K, and stored otherwise (the same result as
                without it; "image_backbone" and "phase" then time 0 ms).
            view_match: run the view step (``cfg.view``: the coloured cloud rendered from the
                cloud's frame, then from the network's pose, then without a prior from a
                ring of viewpoints around the cloud's frame, matched to the image by
                pretrained ALIKED keypoints; its pose replaces the network's when it has
                ``view.min_inliers`` PnP inliers) for this call; None = ``cfg.view.enabled``.
                Needs ``colors``; a colourless cloud is registered by the network alone.
            view_first: with the view step, render from the cloud's frame before the network
                runs, and run the network only when that gives no pose (then the network's
                pose is the view step's second viewpoint). The same pose as without it, at a
                fraction of the time (the node's choice); but a pose found this way has no
                network matches: its correspondences are the view step's (a2si-eval keeps
                the default, False, to measure the network).
            view_spacing: the cloud's point spacing (m) the view step renders at; None =
                measured on ``points`` (~25 ms for a map crop: a map's caller measures it
                once per map).
            view_widen: with ``view_first`` and a prior: when the prior's rendering gives no
                pose, it is rendered again on a canvas widened by this fraction of the image
                width on each side (at most ``view.widen_max``; ``ViewMatcher.register``'s
                ``widen``) before the network runs: a prior whose yaw is uncertain (an
                /initialpose's crop margin, widened by its covariance). 0 = not.

        Returns:
            RegistrationResult; a degenerate but well-formed input (a cloud too small for the
            point backbone) is an unregistered result saying so.

        Raises:
            InputError (a ValueError): empty or all-NaN cloud, wrong shapes or dtypes, singular
                K, image smaller than the coarse patch grid, cloud coordinates beyond
                ``MAX_COORDINATE_M``, a prior that is not a finite rigid (4, 4) transform.
        """
        t0 = time.perf_counter()
        try:
            image, K, finite_points, removed = validate_pair(image, K, points, self.cfg)
            colors = None if colors is None else validate_colors(colors, points)
            prior = None if prior is None else _check_prior(prior)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        points = finite_points
        far = far_outliers(points)
        num_far = int(far.sum())
        if num_far:
            points = points[~far]
            colors = None if colors is None else colors[~far]
        reach = float(np.abs(points).max())
        if reach > MAX_COORDINATE_M:
            raise InputError(f"cloud coordinates reach {reach:.3g} m, beyond {MAX_COORDINATE_M:g} m "
                             "from its origin, where float32 points are coarser than the voxel "
                             "grid; express the cloud in a local frame")
        to_prior = prior
        if prior is not None:
            # Every training cloud is a fragment in its own camera's frame (augmented by ~10 deg
            # and ~6 cm), and the point branch and the 3-D positional encoding depend on the
            # frame: a map crop in the map's frame (z up in ROS, any origin) is far outside
            # what the model saw. It is registered in the prior's camera frame instead, where
            # the prior is the identity, and the pose and points are mapped back below.
            points = transform_points(prior, points)          # float32 in, float32 out
            prior = np.eye(4)
        view_features = self._start_view_features(image, colors, view_match)
        first = None                    # the view step from the cloud's frame, before the network
        if view_features is not None and view_first:
            first = self._view_step(image, K, points, colors, view_features, [np.eye(4)], {},
                                     view_spacing)
            widen = min(view_widen, self.cfg.view.widen_max)
            if not first.matched and widen > 0 and to_prior is not None:
                wide = self._view_step(image, K, points, colors, view_features, [np.eye(4)],
                                       {}, view_spacing, widen)
                wide.ms += first.ms
                if wide.matched:
                    res = _view_result(wide, to_prior, removed, num_far, t0)
                    res.pnp_seeding = (f"the view step from the prior, its rendering widened "
                                       f"by {widen:.2f} of the width (the network did not run)")
                    return res
                wide.reason = f"{first.reason}; widened by {widen:.2f} of the width: {wide.reason}"
                first = wide
            if first.matched:
                return _view_result(first, to_prior, removed, num_far, t0)
        future = self._pyramid_pool.submit(_timed_pyramid, points, self.cfg, colors)
        key = None if image_cache is None else content_digest(image, K)
        cached = image_cache is not None and image_cache.key == key
        if cached:
            img, K_net, scale, image_features = image_cache.value
        else:
            img, K_net, scale = prepare_image(image, K, self.cfg)
        timings = {"preprocess": 1000.0 * (time.perf_counter() - t0)}
        removed_note = "".join(
            f" ({n} {what} removed)" for n, what in ((removed, "NaN/Inf points"),
                                                     (num_far, "far outlier points")) if n)
        with torch.no_grad():
            if cached:
                timings["image_backbone"] = 0.0
                if self.model.phase is not None:
                    timings["phase"] = 0.0
            else:
                image_features = self.model.encode_image(img.to(self.device), timings)
                if image_cache is not None:
                    image_cache.key, image_cache.value = key, (img, K_net, scale, image_features)
            pyramid, timings["point_pyramid"] = future.result()
            sizes = [len(level) for level in pyramid.points]
            if min(sizes) < 2:
                # The point backbone's group norms need two points per level: one is not an
                # error of the caller's data format, just too little geometry to register.
                timings["total"] = 1000.0 * (time.perf_counter() - t0)
                voxel = self.cfg.point.input_voxel * 2 ** (len(sizes) - 1)
                return _unregistered(
                    f"cloud too small for the point backbone: {sizes[-1]} point(s) at its "
                    f"coarsest level ({voxel:g} m voxels; 2 needed) from {len(points)} input "
                    f"points{removed_note}", timings, removed, num_far)
            inputs = ModelInputs(image=img, K=K_net, pyramid=pyramid, original_size=image.shape[:2],
                                 scale=scale, num_invalid_points=removed).to(self.device)
            outputs = self.model(inputs, image_features)
            corr = self.model.match(outputs, self.cfg.matching)
        timings.update(outputs.timings_ms)

        pixels_net = corr.pixels.double().cpu().numpy()
        points_m = corr.points.double().cpu().numpy()
        scores = corr.scores.double().cpu().numpy()
        if global_hypothesis is None:
            global_hypothesis = self.cfg.pnp.global_hypothesis
        # the pose is the same at the network's resolution: only K is scaled
        solver = PoseSolver(self.cfg, self.tracking, self._hypothesis_pool)
        pnp, seeding, pixels_net, points_m, scores = solver.solve(
            outputs, inputs.K, pixels_net, points_m, scores, prior, global_hypothesis, timings)
        registered, T_cam_from_cloud, reason = pnp.registered, pnp.T_cam_from_cloud, pnp.reason
        view = None
        if view_features is not None:
            # the cloud's frame first (unless it already failed before the network): a scan's
            # or fragment's own camera sees most of it, while the network's pose is often far
            # off in a room it never saw
            viewpoints = ([] if first is not None else [np.eye(4)]) + (
                [pnp.T_cam_from_cloud] if pnp.registered else [])
            view = (self._view_step(image, K, points, colors, view_features, viewpoints, timings,
                                    view_spacing)
                    if viewpoints else first)
            if first is not None:
                timings["view"] = timings.get("view", 0.0) + first.ms
                if view is not first and not view.matched:
                    view.reason = f"{first.reason}; the network's pose: {view.reason}"
            ring = (ring_viewpoints(points, self.cfg.view.ring_offset)
                    if not view.matched and to_prior is None else [])
            if ring:
                # a cloud in its sensor's frame (no prior) whose image stands farther off
                around = self._view_step(image, K, points, colors, view_features, ring,
                                         timings, view_spacing)
                if not around.matched:
                    around.reason = (f"{view.reason}; {len(ring)} viewpoints around the "
                                     "cloud's frame: no pose")
                view = around
        if view is not None and view.matched:
            registered, T_cam_from_cloud, reason = True, view.T_cam_from_cloud, ""
        if to_prior is not None:
            points_m = transform_points(invert_transform(to_prior), points_m)
            if registered:
                T_cam_from_cloud = T_cam_from_cloud @ to_prior
        timings["total"] = 1000.0 * (time.perf_counter() - t0)

        sx, sy = inputs.scale
        pixels = np.stack([(pixels_net[:, 0] + 0.5) / sx - 0.5,
                           (pixels_net[:, 1] + 0.5) / sy - 0.5], axis=1)
        count = len(pixels)
        if not registered:
            reason += removed_note
            if view is not None:
                reason += f"; view step: {view.reason}"
        return RegistrationResult(
            registered=registered, T_cam_from_cloud=T_cam_from_cloud, pixels=pixels,
            points=points_m, scores=scores, inliers=pnp.inliers, num_inliers=pnp.num_inliers,
            inlier_ratio=pnp.num_inliers / count if count else 0.0, timings_ms=timings,
            reason=reason, num_invalid_points=inputs.num_invalid_points,
            num_outlier_points=num_far, pnp_iterations=seeding.iterations,
            pnp_seeding=seeding.reason,
            pose_source="view" if view is not None and view.matched else "network",
            view_inliers=0 if view is None else view.num_inliers)

    def _start_view_features(self, image: np.ndarray, colors: np.ndarray | None,
                             view_match: bool | None):
        """The camera image's keypoints for the view step, computed on a worker thread
        beside the network (torch releases the GIL; a second core runs it), or None when the
        step does not run for this call."""
        if view_match is None:
            view_match = self.cfg.view.enabled
        if not view_match or colors is None:
            return None
        return self._view_pool.submit(self.view_matcher().image_features, image)

    def view_matcher(self) -> ViewMatcher:
        """The view step's ViewMatcher with ``cfg.view`` (made again when that changed)."""
        if self._view_matcher is None or self._view_matcher.cfg != self.cfg.view:
            self._view_matcher = ViewMatcher(self.cfg.view, self.device)
        return self._view_matcher

    def _view_step(self, image: np.ndarray, K: np.ndarray, points: np.ndarray,
                   colors: np.ndarray, view_features, viewpoints: list[np.ndarray],
                   timings: dict[str, float], spacing: float | None = None,
                   widen: float = 0.0) -> ViewMatch:
        """The view step's ``ViewMatch`` from ``viewpoints`` (tried in order; ``widen``:
        ``ViewMatcher.register``'s), with the image's keypoints from the ``view_features``
        future (the first rendering's are found while it runs)."""
        colors = colors if colors.dtype == np.uint8 else np.round(255 * colors).astype(np.uint8)
        view = self._view_matcher.register(image, K, points, colors, viewpoints,
                                           spacing=spacing, features=view_features,
                                           widen=widen)
        timings["view"] = timings.get("view", 0.0) + view.ms
        return view


def _view_result(view: ViewMatch, to_prior: np.ndarray | None, removed: int, num_far: int,
                 t0: float) -> RegistrationResult:
    """A registration by the view step alone (``view_first``): its inliers are the result's
    correspondences, mapped back from the prior's camera frame to the cloud's."""
    T, points = view.T_cam_from_cloud, view.points
    if to_prior is not None:
        T = T @ to_prior
        points = transform_points(invert_transform(to_prior), points)
    count = len(view.pixels)
    total = 1000.0 * (time.perf_counter() - t0)
    return RegistrationResult(
        registered=True, T_cam_from_cloud=T, pixels=np.asarray(view.pixels, np.float64),
        points=np.asarray(points, np.float64), scores=np.ones(count),
        inliers=np.ones(count, bool), num_inliers=view.num_inliers,
        inlier_ratio=1.0 if count else 0.0, timings_ms={"view": view.ms, "total": total},
        num_invalid_points=removed, num_outlier_points=num_far,
        pnp_seeding="the view step from the cloud's frame (the network did not run)",
        pose_source="view", view_inliers=view.num_inliers)


def search_map(registrar: Registrar, image: np.ndarray, K: np.ndarray, points: np.ndarray,
               colors: np.ndarray | None, crops: list[np.ndarray]) -> SearchOutcome:
    """Register ``image`` against every crop of a map (``localization.grid_crops`` index
    arrays into ``points`` / ``colors``); the registration with the most inliers wins.

    Each crop is a pose hypothesis of its own, so the whole-image one is off (it would
    multiply the search's cost: p90 7 s instead of ~5 s on the far-view map), and the image's
    features, which do not depend on the crop, are computed for the first crop and reused."""
    cache = ImageCache()
    # global_search hands the callback points[crop]; given the identity index array as the
    # points, it hands over the crop's indices, which select the colours as well
    return global_search(
        lambda idx: registrar.register(image, K, points[idx],
                                       None if colors is None else colors[idx],
                                       global_hypothesis=False, image_cache=cache,
                                       view_match=False),
        crops, np.arange(len(points)), time.monotonic)


def _check_prior(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not is_rigid(T):
        raise ValueError(f"prior must be a finite rigid (4,4) transform, got shape {T.shape}")
    return T


def _unregistered(reason: str, timings: dict[str, float], removed: int, num_far: int
                  ) -> RegistrationResult:
    return RegistrationResult.without_matches(False, np.eye(4), timings_ms=timings, reason=reason,
                                              num_invalid_points=removed,
                                              num_outlier_points=num_far)


def _timed_pyramid(points, cfg: ModelConfig, colors: np.ndarray | None):
    t0 = time.perf_counter()
    pyramid = build_point_pyramid(points, cfg.point, colors)
    return pyramid, 1000.0 * (time.perf_counter() - t0)
