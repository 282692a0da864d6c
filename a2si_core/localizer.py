"""a2si_core.localizer: what register_node does with one camera image, without ROS.

``Localizer.localize`` takes one undistorted image (with its intrinsics, stamp and, in
fragment mode, its local cloud) and returns an ``Outcome``: registered and accepted, not
registered, or rejected by the acceptance gate, with the reason. In map mode it holds the
map (its points, colours, cell index and global-search crops), the pending external prior,
the tracker (TRACKING / LOST / SEARCHING, the motion model) and the last accepted pose the
jump check compares with. The node (a2si_ros.register_node) only converts messages into
these calls and publishes what comes back; an offline evaluator can drive the same object.

Threading: subscription callbacks call ``set_map``, ``set_prior``, ``request_relocalize``
and ``restart`` while the inference thread calls ``localize``; the state they share is under
``lock``. The tracker and ``seed_uncertainty`` belong to the inference thread.

About 810 lines on purpose: map mode's whole per-image policy (flow, alignment, registration
around the prediction, recovery, search, the catch-up after a slow registration, a trusted
initial pose, its alignment and its confirmation, the painting of a colourless map, the
gate's bookkeeping) reads in one place, a method a step; the maths are in the modules it
calls (map_flow, map_alignment, map_paint, acceptance, tracking, localization).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from a2si_core import acceptance, flow_tracking, frames, localization
from a2si_core.map_alignment import map_spacing
from a2si_core.map_flow import MapFlow
from a2si_core.map_paint import MapPaint
from a2si_core.node_params import (align_config, base_from_camera, flow_config, paint_config,
                                   pose_filter_config, tracking_config, view_search_config)
from a2si_core.pose_filter import PoseFilter
from a2si_core.registrar import RegistrationResult, search_map
from a2si_core.tracking import Tracker, TrackingState
from a2si_core.map_view_search import MapViewSearch
from a2si_core.view_index import ViewIndex

REGISTERED, NOT_REGISTERED, REJECTED = "registered", "not_registered", "rejected"
# the pose_source of an initial pose confirmed by the alignment (``align_initial_pose``)
ALIGNED_INITIAL_POSE = "aligned initial pose"
# the view_matching switch as Registrar.register's view_match (None = the model config's).
# The node registers with view_first: the network runs only when the view step from the
# cloud's frame (map mode: the crop at the prior) fails; the same poses in less time
# (docs/experiments.md, 2026-12-24 fifth session).
_SWITCH = {"model": None, "on": True, "off": False}
# Map mode: a registration slower than this (s; a camera at 10-30 Hz dropped several images
# meanwhile) is followed by the flow through the dropped images (``Localizer.catch_up``);
# after quicker ones the next image is near enough for the flow as it is.
_CATCH_UP_AFTER_S = 0.25


@dataclass
class Outcome:
    """The answer for one image. ``status`` is REGISTERED (``res`` accepted, in
    ``cloud_frame``), NOT_REGISTERED (``res`` may be None: nothing was registered) or
    REJECTED (registered, but refused by the gate); ``message`` says why, as the node's
    diagnostic does; ``seconds`` is the registration time. ``T_cam_from_cloud`` is the pose to
    publish when REGISTERED: ``res``'s, smoothed in map mode when pose smoothing is on
    (a2si_core.pose_filter; ``res`` keeps the registered one)."""
    status: str
    message: str
    res: object = None
    cloud_frame: str = ""
    seconds: float = 0.0
    T_cam_from_cloud: np.ndarray | None = None


class Localizer:
    """The node's per-image policy over a ``Registrar`` and the parameter dict ``p`` (the
    names of a2si_core.node_params)."""

    def __init__(self, registrar, params: dict, map_mode: bool,
                 log: Callable[[str], None] | None = None, background_checks: bool = False):
        """``background_checks``: the optical flow's check registrations run on a worker
        thread (``MapFlow``; the node), else in the image's own call (offline)."""
        self.registrar = registrar
        self.p = dict(params)
        self.map_mode = map_mode
        self.log = log or (lambda _msg: None)
        self.lock = threading.Lock()
        self.map_points: np.ndarray | None = None
        self.map_colors: np.ndarray | None = None   # (N,3) uint8 rows of map_points
        # a map without colours: the colours its points were painted with from the camera's
        # images (``paint_map``), made with the map, used only while painting is on
        self.map_paint: MapPaint | None = None
        # a map without colours given the paint of an earlier run: (points, colours, index) of
        # that paint, the map the global search runs on (frozen: its view index is built once)
        self.search_map: tuple[np.ndarray, np.ndarray, localization.MapIndex] | None = None
        self.map_frame = ""
        self.map_crops: list[np.ndarray] | None = None
        # per-map cell index for the frustum crop, built when the map arrives (content-keyed)
        self.map_index: localization.MapIndex | None = None
        # an external prior (topic) not yet applied: it seeds the tracker at the next image
        self.prior: np.ndarray | None = None   # T_cam_from_map
        # an /initialpose base pose's uncertainty, pending with ``prior`` (under the lock), then,
        # once it seeded the tracker, ``seed_uncertainty`` (inference thread only): it widens the
        # crops around that seed until a pose is accepted (None: crop_margin alone)
        self.prior_uncertainty: frames.PlanarUncertainty | None = None
        self.seed_uncertainty: frames.PlanarUncertainty | None = None
        # the external prior the current image's registration applied (inference thread
        # only): with ``trust_initial_pose``, the pose when that registration gives none
        self.seed_applied: np.ndarray | None = None
        # ``confirm_initial_pose``: an external prior seeded the tracker and no pose was
        # accepted since (inference thread only): the registrations around it re-initialise,
        # and on a map with colours must be confirmed by them as a recovery's or a search's
        self.seed_unconfirmed = False
        # the T_base_from_camera that turned that base pose into the camera prior (its
        # horizontal offset widens the margin); None = the extrinsic parameters
        self.prior_extrinsic: np.ndarray | None = None
        self.seed_extrinsic: np.ndarray | None = None
        self.accepted: tuple[int, np.ndarray, str] | None = None  # (stamp, T_cam_from_cloud, frame)
        # None while ``accepted`` is a registered pose; (m, deg) of extra jump allowance while
        # it is an external prior (``prior_gate``)
        self.accepted_slack: tuple[float, float] | None = None
        self.tracker = Tracker(tracking_config(self.p))
        self.registrar.tracking = self.tracker.cfg
        # map mode: smooths the published poses; the tracker keeps the registered ones
        self.smoother = PoseFilter(pose_filter_config(self.p))
        self.relocalize_requested = False
        # map mode: optical flow, its checks and the alignment to the map's colours
        # (a2si_core.map_flow); ``flow_stale`` (under the lock): a map, prior,
        # relocalization or restart came in since the tracks were made
        self.flow = MapFlow(registrar, flow_config(self.p), background_checks,
                            align_config(self.p))
        self.flow_stale = False
        # map mode: the global search by renderings of a coloured map (its index per map)
        self.view_search = MapViewSearch(background=background_checks)
        # map mode: the last ``localize``, with the catching up before it, took longer than
        # _CATCH_UP_AFTER_S and left the tracker TRACKING: ``catch_up`` may follow the
        # images dropped meanwhile
        self.slow_registration = False
        self._caught_up_s = 0.0        # seconds spent in ``catch_up`` since that ``localize``
        # ``flow.alignments`` when the map was last painted: a newer alignment paints again
        self._alignments_painted = 0

    # ------------------------------------------------------------------ inputs
    def set_params(self, new: dict) -> None:
        """New parameter values (already validated); the search crops follow their settings."""
        if any(new[k] != self.p[k] for k in ("global_crop_size", "global_stride",
                                              "global_max_crops", "min_cloud_points")):
            self.map_crops = None
        self.p = dict(new)
        self.tracker.cfg = self.registrar.tracking = tracking_config(new)
        self.smoother.cfg = pose_filter_config(new)
        self.flow.cfg = flow_config(new)
        self.flow.aligner.cfg = align_config(new)
        if self.map_paint is not None:
            self.map_paint.cfg = paint_config(new)

    def close(self) -> None:
        """Stop background work that outlives an image (the view index's build)."""
        self.view_search.close()

    def set_map(self, points: np.ndarray, colors: np.ndarray | None, frame: str,
                paint: tuple[np.ndarray, np.ndarray] | None = None) -> str:
        """Take a map (already filtered); returns how it was indexed. The same content again
        (a latched map re-sent, a renewed subscription) keeps its index and search crops; a new
        one is indexed once, here, not per image. ``paint``: (P, 3) points and (P, 3) uint8
        colours an earlier run painted on this map without colours (``MapPaint.seed``); the
        search runs on them. ValueError when the map cannot be indexed or takes no paint."""
        t0 = time.monotonic()
        if paint is not None and colors is not None:
            raise ValueError("a map with colours takes no paint (map_paint_file is for a map "
                             "without colours)")
        key = localization.map_content_hash(points)
        if colors is not None:       # the view index renders the colours: they key it too
            key += localization.map_content_hash(colors)
        index = self.map_index
        # the same map again keeps what it has, the paint grown since included
        same = index is not None and index.key == key
        if not same:
            index = localization.MapIndex(points, key=key)
        spacing = self.flow.spacing if same else _spacing_or_none(points)
        seeded, search_map = None, None
        if colors is None and not same:
            seeded = MapPaint(len(points), paint_config(self.p))
            if paint is not None:
                # half the spacing: the points themselves, not their neighbours (a point
                # fused again lies within it)
                seeded.seed(points, paint[0], paint[1], 0.5 * (spacing or 0.0))
                search_map = _painted_map(points, seeded)
        with self.lock:
            self.map_points, self.map_frame, self.map_colors = points, frame, colors
            self.map_index = index
            if not same:
                self.map_paint, self.search_map = seeded, search_map
                self.map_crops = None
                self.view_search.forget()
                # once per map, not per registration; read by the inference thread without
                # the lock: at worst one rendering uses the old map's spacing
                self.flow.spacing = spacing
            self.accepted = None
            self.flow_stale = True
        carried = "" if search_map is None else \
            f", {len(search_map[0])} points painted as before"
        return ("same content as the current map, index kept" if same else
                f"indexed in {index.num_cells} cells in {time.monotonic() - t0:.2f} s{carried}")

    def set_prior(self, T_cam_from_map: np.ndarray,
                  uncertainty: frames.PlanarUncertainty | None = None,
                  T_base_from_camera: np.ndarray | None = None) -> None:
        """An external prior: it seeds the tracker at the next image. ``uncertainty`` (of a
        base pose, with the ``T_base_from_camera`` that made it a camera prior) widens the
        crops around it until a pose is accepted."""
        with self.lock:
            self.prior = T_cam_from_map
            self.prior_uncertainty = uncertainty
            self.prior_extrinsic = T_base_from_camera
            # a re-initialisation, not a jump (with prior_gate the prior itself becomes the
            # jump reference when the next image applies it)
            self.accepted = None
            self.flow_stale = True

    def request_relocalize(self) -> None:
        """Forget the pose; search the map globally from the next image."""
        with self.lock:
            self.relocalize_requested = True
            self.flow_stale = True
            self.prior = None       # the request overrides a prior not yet applied
            self.prior_uncertainty = None

    def restart(self) -> None:
        """The input streams' clock jumped back: poses before it say nothing about the next,
        nor does the motion model built from them (an external prior still pending seeds the
        tracker instead)."""
        with self.lock:
            self.accepted = None
            self.relocalize_requested = self.map_mode
            self.flow_stale = True

    def painted_map(self) -> tuple[np.ndarray, np.ndarray, str, int] | None:
        """The map painted so far (``paint_map`` on a map without colours): (P, 3) points,
        (P, 3) uint8 RGB colours, the map's frame, and the paint's version (it grows with
        each painting; a new map or a cleared paint starts again); None when nothing is
        painted."""
        with self.lock:
            points, paint, frame = self.map_points, self.map_paint, self.map_frame
        if paint is None or points is None or not paint.num_painted:
            return None
        pts, colors = paint.painted_cloud(points)
        return pts, colors, frame, paint.version

    def has_prior(self) -> bool:
        """A prior is pending or the tracker follows a pose (reported in the diagnostics)."""
        return self.prior is not None or self.tracker.state is TrackingState.TRACKING

    # ------------------------------------------------------------------ per image
    def on_failure(self) -> None:
        """This image got no accepted pose; in map mode ``max_rejections`` in a row -> LOST.
        Called by ``localize`` itself, and by its caller when ``localize`` raised."""
        if self.map_mode:
            self.tracker.on_rejected()

    def localize(self, image: np.ndarray, K: np.ndarray, stamp_ns: int,
                 cloud: np.ndarray | None = None, cloud_frame: str = "",
                 cloud_colors: np.ndarray | None = None,
                 cloud_prior: np.ndarray | None = None) -> Outcome:
        """Register ``image`` (undistorted, the model's input) and judge the result. Fragment
        mode: against ``cloud`` (``cloud_prior``: a (4,4) T_cam_from_cloud known beforehand,
        e.g. from TF); map mode: the optical flow's pose (``flow_tracking``), else against the
        map around the prior, or by a global search. Refused input raises InputError."""
        self.slow_registration = False
        out = self._localize(image, K, stamp_ns, cloud, cloud_frame, cloud_colors, cloud_prior)
        # catching up through many dropped images is as slow as a registration: the images
        # dropped while it ran are caught up through next (on real frames at 10 Hz, a 0.95 s
        # registration left 8 images to follow, and the 2 dropped meanwhile were lost)
        busy_s, self._caught_up_s = out.seconds + self._caught_up_s, 0.0
        self.slow_registration = (self.map_mode and out.status == REGISTERED
                                  and busy_s > _CATCH_UP_AFTER_S
                                  and self.tracker.state is TrackingState.TRACKING)
        return out

    def catch_up(self, image: np.ndarray, K: np.ndarray, stamp_ns: int) -> Outcome | None:
        """Map mode, after a ``localize`` that, with the catching up before it, took longer
        than ``_CATCH_UP_AFTER_S`` (``slow_registration``): carry the optical flow through
        ``image``, one the node dropped meanwhile (oldest first, undistorted), so that the next
        image is tracked from where the camera is, not registered at a prediction that old.
        Returns the image's outcome, REGISTERED (the node may publish it late); None (and no
        more catching up until the next slow registration) when the flow cannot follow it."""
        if not (self.slow_registration and self.flow.cfg.enabled):
            return None
        t0 = time.monotonic()
        flow_res, gray, T_flow = self._flow_step(image, K, stamp_ns)
        if flow_res is None or self.rejection(stamp_ns, flow_res, self.map_frame):
            self.slow_registration = False
            self._caught_up_s += time.monotonic() - t0
            return None
        out = self._flow_pose(image, gray, K, stamp_ns, flow_res, T_flow, t0)
        self._caught_up_s += time.monotonic() - t0
        self.slow_registration = out.status == REGISTERED
        return out if self.slow_registration else None

    def _localize(self, image: np.ndarray, K: np.ndarray, stamp_ns: int, cloud, cloud_frame,
                  cloud_colors, cloud_prior) -> Outcome:
        """``localize``'s policy."""
        t0 = time.monotonic()
        if not self.map_mode:
            res = self.registrar.register(image, K, cloud, cloud_colors, prior=cloud_prior,
                                          view_match=_SWITCH[self.p["view_matching"]],
                                          view_first=True)
            note = "" if cloud_prior is None else " (prior from TF)"
            return self._judge(stamp_ns, res, cloud_frame, note, t0)
        flow_res, gray, T_flow = self._flow_step(image, K, stamp_ns)
        if flow_res is not None and not self.rejection(stamp_ns, flow_res, self.map_frame):
            return self._flow_pose(image, gray, K, stamp_ns, flow_res, T_flow, t0)
        # no flow pose: the network registers the image and (re-)anchors the flow's tracks
        # (a check still in flight finishes first: the registrar is not reentrant)
        self._collect_check(wait=True)
        res, cloud_frame, note = self._register_map(image, K, stamp_ns)
        seed, self.seed_applied = self.seed_applied, None
        if res is None:
            self.on_failure()
            return Outcome(NOT_REGISTERED, note, None, "", time.monotonic() - t0)
        if getattr(res, "pose_source", "") == "initial pose":
            # trusted on a map it paints: the colours come from it, nothing to align it to
            outcome = self._accept(stamp_ns, res, cloud_frame, "registered: the initial pose, "
                                   "trusted (trust_initial_pose; the map is painted from it)"
                                   + self._paint(image, K, seed, seed=True), t0)
            return self._anchor(gray, K, image.shape, res, True, outcome)
        if getattr(res, "pose_source", "") == ALIGNED_INITIAL_POSE:
            # aligned already, and within the prior gate's limits by construction
            return self._anchor(gray, K, image.shape, res, True,
                                self._judge(stamp_ns, res, cloud_frame, note, t0))
        res, aligned, note, unconfirmed = self._align_registration(image, gray, K, stamp_ns,
                                                                    res, cloud_frame, note)
        trusted = seed is not None and self.p["trust_initial_pose"]
        if unconfirmed and self.seed_unconfirmed and not trusted:
            res, aligned, note, unconfirmed = self._search_after_prior(
                image, gray, K, stamp_ns, res, note, unconfirmed)
        if unconfirmed:
            self.on_failure()
            outcome = Outcome(REJECTED, f"rejected: {unconfirmed}{note}", res, cloud_frame,
                              time.monotonic() - t0)
            if not trusted:
                return outcome
        else:
            outcome = self._judge(stamp_ns, res, cloud_frame, note, t0)
        if outcome.status != REGISTERED and trusted:
            # no correspondences: its covariance is unknown, and the flow anchors at the
            # corners of the map in its view
            res = RegistrationResult.without_matches(True, seed, pose_source="initial pose",
                                                     pnp_seeding="the initial pose, trusted")
            outcome = self._accept(stamp_ns, res, cloud_frame,
                                   f"registered: the initial pose, trusted (trust_initial_pose; "
                                   f"{outcome.message})", t0)
        if outcome.status == REGISTERED:
            outcome.message += self._paint(image, K, res.T_cam_from_cloud)
        return self._anchor(gray, K, image.shape, res, aligned is not None, outcome)

    def _anchor(self, gray, K: np.ndarray, shape: tuple, res, aligned: bool,
                outcome: Outcome) -> Outcome:
        """An accepted registration (``outcome``) anchors the flow's tracks anew at its pose
        (``aligned``: that pose was aligned to the map's colours); returns ``outcome``."""
        if outcome.status == REGISTERED and self.flow.cfg.enabled:
            self.flow.anchor(gray, K, res.T_cam_from_cloud, res.points[res.inliers],
                             self._map_crop(res.T_cam_from_cloud, K, shape), aligned)
        return outcome

    def _judge(self, stamp_ns: int, res, cloud_frame: str, note: str, t0: float) -> Outcome:
        """The Outcome of a registration (or a flow pose): refused, rejected by the gate, or
        accepted (the tracker, the smoother and the jump reference then follow it)."""
        seconds = time.monotonic() - t0
        if not res.registered:
            self.on_failure()
            return Outcome(NOT_REGISTERED, f"not registered: {res.reason}{note}", res,
                           cloud_frame, seconds)
        reject = self.rejection(stamp_ns, res, cloud_frame)
        if reject:
            self.on_failure()
            return Outcome(REJECTED, f"rejected: {reject}{note}", res, cloud_frame, seconds)
        via = " (view step)" if getattr(res, "pose_source", "") == "view" else ""
        return self._accept(stamp_ns, res, cloud_frame, f"registered with "
                            f"{acceptance.pose_inliers(res)} inliers{via}{note}", t0)

    def _accept(self, stamp_ns: int, res, cloud_frame: str, message: str, t0: float) -> Outcome:
        """``res``'s pose accepted: the tracker, the smoother and the jump reference follow it."""
        seconds = time.monotonic() - t0
        with self.lock:
            reinitialised = self.accepted is None or self.accepted_slack is not None
            self.accepted = (stamp_ns, res.T_cam_from_cloud, cloud_frame)
            self.accepted_slack = None
        T_out = res.T_cam_from_cloud
        if self.map_mode:
            self.tracker.on_accepted(stamp_ns * 1e-9, res.T_cam_from_cloud)
            self.seed_uncertainty = None    # the accepted pose, not the seed, is the prior now
            self.seed_unconfirmed = False
            if reinitialised:               # a seed, recovery or search: nothing to blend with
                self.smoother.reset()
            T_out = self.smoother.update(stamp_ns * 1e-9, res.T_cam_from_cloud)
        return Outcome(REGISTERED, message, res, cloud_frame, seconds, T_out)

    def _flow_step(self, image: np.ndarray, K: np.ndarray, stamp_ns: int):
        """(the flow's result for this image, with the corrected pose, or None; the image in
        grey or None; the flow's own pose or None): None without flow tracking, while not
        TRACKING, and when a map, prior, relocalization or restart arrived since the last
        image (the tracks belong to what came before)."""
        if not self.flow.cfg.enabled:
            return None, None, None
        gray = flow_tracking.to_gray(image)
        with self.lock:
            # set by set_map, set_prior, request_relocalize and restart alike
            stale, self.flow_stale = self.flow_stale, False
        if stale or self.tracker.state is not TrackingState.TRACKING:
            self.flow.reset()
            return None, gray, None
        res, T_flow = self.flow.track(gray, K, self.tracker.prior(stamp_ns * 1e-9))
        return res, gray, T_flow

    def _flow_pose(self, image: np.ndarray, gray: np.ndarray, K: np.ndarray, stamp_ns: int,
                   res, T_flow: np.ndarray, t0: float) -> Outcome:
        """Accept the flow's pose, with the correction of the checks that finished (every
        ``flow_check_interval``-th image starts one); new tracks when they run low."""
        note = f" ({res.pnp_seeding})" + self._collect_check()
        if self.flow.check_due():
            with self.lock:
                pts, colors, index = self.map_points, self.map_colors, self.map_index
            idx, _ = self._crop(res.T_cam_from_cloud, K, image.shape, index, widen=False)
            if len(idx) >= self.p["min_cloud_points"]:
                self.flow.start_check(image, K, T_flow, res.T_cam_from_cloud, pts[idx],
                                      None if colors is None else colors[idx])
                note += self._collect_check()     # finished already without the worker
        paint_now = False
        if self.flow.align_due():      # on the worker thread, as the checks
            T_pose = T_flow @ self.flow.D
            # nothing painted in view to align to: this image paints it
            paint_now = not self.flow.start_alignment(gray, K, T_flow, T_pose,
                                                      self._color_view(T_pose, K, image.shape))
            note += self._collect_check()     # finished already without the worker
        # a painted map is painted further once an alignment has corrected the pose (not
        # before: the points this image paints would agree with its pose, right or wrong)
        paint_now |= self.flow.alignments != self._alignments_painted
        res.T_cam_from_cloud = T_flow @ self.flow.D
        outcome = self._judge(stamp_ns, res, self.map_frame, note, t0)
        if outcome.status == REGISTERED and paint_now:
            self._alignments_painted = self.flow.alignments
            outcome.message += self._paint(image, K, res.T_cam_from_cloud)
        if self.flow.needs_tracks:
            self.flow.add_tracks(gray, K, T_flow, self._map_crop(T_flow, K, image.shape))
        return outcome

    def _align_registration(self, image: np.ndarray, gray, K: np.ndarray, stamp_ns: int, res,
                            cloud_frame: str, note: str):
        """The map's colours applied to a network result (``map_alignment``): its pose
        aligned; when the gate would refuse it (or there is none) and the tracker predicts a
        pose, that prediction aligned instead; a re-initialisation (no prediction: recovery,
        search) that does not align is unconfirmed, and so is, on a painted map, a pose that
        does not align to the painted points in its view when the prediction does not either.
        Returns (result, alignment or None, note, why it is unconfirmed or '')."""
        aligned, predicted = None, self.tracker.prior(stamp_ns * 1e-9)
        picture = image if gray is None else gray       # grey when the flow made it
        contradicted = ""
        if res.registered:
            view = self._color_view(res.T_cam_from_cloud, K, image.shape)
            aligned, align_note, moved = self.flow.align(picture, K, res, view)
            self._corrected(moved)
            note += align_note
            if aligned is None and view[1] is not None and self.map_colors is None:
                # the colours were painted from the trusted start and the poses since: a
                # network pose they do not confirm contradicts them (the tune rooms: a
                # registration 2 m off after the flow was lost, accepted and painted from).
                # A view-step pose too (the search on an earlier run's paint): a paint holds
                # only what was seen, and a look-alike of it was found 0.6 m off in an
                # unseen room when such poses were let through (docs/experiments.md)
                contradicted = "the colours painted on the map do not confirm it"
        refused = res.reason if not res.registered else "" if aligned is not None else \
            contradicted or self.rejection(stamp_ns, res, cloud_frame)
        if refused and predicted is not None:
            view = self._color_view(predicted, K, image.shape)
            got, aligned, align_note = self.flow.align_prediction(picture, K, predicted, view)
            if got is not None:
                res, note = got, f" (the network: {refused}{note}){align_note}"
                contradicted = ""
        if contradicted:
            return res, None, note, contradicted
        reinitialises = predicted is None or self.seed_unconfirmed
        if reinitialises and aligned is None and res.registered and \
                self.flow.aligner.cfg.enabled and self.map_colors is not None and \
                getattr(res, "pose_source", "") != "view":
            # nothing judges a network pose at a recovery or search: on a map with colours,
            # one the alignment cannot confirm was a look-alike more often than not
            # (docs/experiments.md). With confirm_initial_pose, nor around an initial pose,
            # which the gate widens by its uncertainty: from RViz's 0.5 m / 15 deg, 4 of 32
            # unseen rooms took a network pose 0.6-1.8 m off and followed it for the whole
            # run (2026-12-25, thirteenth session). A view-step pose is its own
            # confirmation by the map's colours (its matches are to their rendering, by
            # descriptors that tolerate the exposure changes the alignment's corner
            # tracking does not: a map of other frames refused 6 of 6 correct view-search
            # poses, 2-4 cm off)
            return res, None, note, "the map's colours do not confirm this re-initialisation"
        return res, aligned, note, ""

    def _search_after_prior(self, image: np.ndarray, gray, K: np.ndarray, stamp_ns: int, res,
                            note: str, unconfirmed: str):
        """A registration around an initial pose that the map's colours do not confirm: the
        map searched by its views at once (its pose then judged as any, by the prior gate
        too), rather than registering around that pose again until LOST. Returns
        ``_align_registration``'s tuple: the search's, or the unconfirmed registration's
        when the view search does not apply or finds nothing."""
        with self.lock:
            pts, colors, index, frame = (self.map_points, self.map_colors, self.map_index,
                                         self.map_frame)
        if not (self.p["global_search"] and self._view_search_applies(colors)):
            return res, None, note, unconfirmed
        found = self._search_views(image, K, pts, colors, index, frame)
        if found is None or found[0] is None:
            why = "the map's views could not be indexed" if found is None else found[2]
            return res, None, f"{note}; then {why}", unconfirmed
        first = f" (around the initial pose: {unconfirmed}{note})"
        return self._align_registration(image, gray, K, stamp_ns, found[0], frame,
                                        first + found[2])

    def _collect_check(self, wait: bool = False) -> str:
        """A finished check or alignment into the flow's correction (``MapFlow.collect``); a
        correction that moves the pose more than ``jump_noise`` is no jump for the gate: it
        re-initialises the pose."""
        note, moved = self.flow.collect(self.p["min_inliers"], wait)
        self._corrected(moved)
        return note

    def _corrected(self, moved: float) -> None:
        """A correction (a check's, an alignment's) that moved the pose ``moved`` m: beyond
        ``jump_noise`` it is no jump for the gate, it re-initialises the pose."""
        if moved > self.p["jump_noise"]:
            with self.lock:
                self.accepted = None

    def _map_crop(self, T: np.ndarray, K: np.ndarray, shape: tuple) -> np.ndarray:
        """The map points in view at ``T`` (the plain crop): the flow's new tracks."""
        with self.lock:
            pts, index = self.map_points, self.map_index
        if pts is None:
            return np.zeros((0, 3))
        return pts[self._crop(T, K, shape, index, widen=False)[0]]

    def _color_view(self, T: np.ndarray, K: np.ndarray, shape: tuple):
        """What the alignment renders at ``T``: (the map points in view, their colours), the
        painted ones of a painted map, or (the points in view, None) when there are no
        colours to align to."""
        with self.lock:
            pts, colors, index, paint = (self.map_points, self.map_colors, self.map_index,
                                         self.map_paint)
        if pts is None:
            return np.zeros((0, 3)), None
        idx, _ = self._crop(T, K, shape, index, widen=False)
        if colors is not None:
            return pts[idx], colors[idx]
        if paint is not None and paint.cfg.enabled:
            return paint.view(pts, idx)
        return pts[idx], None

    def _paints(self) -> bool:
        """The map has no colours and ``paint_map`` is on: its colours are painted."""
        paint = self.map_paint
        return paint is not None and paint.cfg.enabled

    def _paint(self, image: np.ndarray, K: np.ndarray, T: np.ndarray, seed: bool = False) -> str:
        """A map without colours, ``paint_map`` on: paint the points ``image`` sees at its
        accepted pose ``T`` (``map_paint``), once a trusted initial pose (``seed``) has
        painted first; returns the note for the outcome's message."""
        with self.lock:
            pts, index, paint = self.map_points, self.map_index, self.map_paint
        # the network's poses alone paint their errors in: on the tune rooms, from its first
        # registration (11-13 cm off in three of four) the alignments then held the pose
        # there and the checks no longer corrected it (docs/experiments.md)
        if paint is None or not paint.cfg.enabled or not (seed or paint.num_painted):
            return ""
        if self.flow.spacing is None:     # a map of duplicates (set_map measured it)
            return ""
        if seed:
            # a new start the user trusts is the authority: the colours painted since the
            # last one would pull the flow back to where it was, which may be why they
            # gave a new one
            paint.clear()
        idx, _ = self._crop(T, K, image.shape, index, widen=False)
        num = paint.paint(image, K, T, pts, idx, self.flow.spacing)
        return f" (painted {num} map points)" if num else ""

    def rejection(self, stamp_ns: int, res, cloud_frame: str) -> str:
        """The acceptance gate (``a2si_core.acceptance``) against the last accepted pose (or,
        with ``prior_gate``, an external prior not yet followed by an accepted pose)."""
        with self.lock:
            ref, slack = self.accepted, self.accepted_slack
        return acceptance.rejection(self.p, res, cloud_frame, stamp_ns, ref, slack)

    def _register_map(self, image: np.ndarray, K: np.ndarray, stamp_ns: int):
        """Register against the crop at the tracker's prediction; while LOST (after
        ``max_rejections``), for ``recovery_frames`` frames, against the crop at an earlier
        accepted pose; else search the map globally (the first image, a relocalization
        request, the recovery spent). Returns (result or None, map frame, note)."""
        with self.lock:
            pts, map_frame, index = self.map_points, self.map_frame, self.map_index
            colors = self.map_colors
            if pts is None:
                return None, "", f"no map received on '{self.p['map_topic']}' yet"
            external, self.prior = self.prior, None
            uncertainty, self.prior_uncertainty = self.prior_uncertainty, None
            extrinsic, self.prior_extrinsic = self.prior_extrinsic, None
            relocalize, self.relocalize_requested = self.relocalize_requested, False
        p, tracker, stamp_s = self.p, self.tracker, stamp_ns * 1e-9
        if relocalize:
            tracker.relocalize()
        self.seed_applied = external
        if external is not None:
            tracker.seed(stamp_s, external)
            self.seed_unconfirmed = p["confirm_initial_pose"]
            self.seed_uncertainty, self.seed_extrinsic = uncertainty, extrinsic
            if p["prior_gate"]:
                with self.lock:     # the prior is the first registration's jump reference
                    self.accepted = (stamp_ns, external, map_frame)
                    self.accepted_slack = (0.0, 0.0) if uncertainty is None else \
                        frames.prior_jump_slack(uncertainty, self._seed_extrinsic())
        if external is not None and p["trust_initial_pose"] and self._paints():
            # the start the user trusts is the pose, and the map is painted from it: the
            # network's registration of the first image could only disagree (rooms never
            # trained on: 0.5-0.7 m off from a start 2 cm off, docs/experiments.md)
            res = RegistrationResult.without_matches(True, external, pose_source="initial pose",
                                                     pnp_seeding="the initial pose, trusted")
            return res, map_frame, ""
        if external is not None and p["align_initial_pose"]:
            res, note = self._aligned_initial_pose(image, K, external)
            if res is not None:
                return res, map_frame, note
        prior = tracker.prior(stamp_s)
        lost_note = "no prior pose and global_search is off"
        if prior is None:
            self.seed_uncertainty = None    # LOST or searching: the seed no longer applies
        else:
            source = "topic" if external is not None else "motion model"
            idx, margin = self._crop(prior, K, image.shape, index)
            if len(idx) >= p["min_cloud_points"]:
                return self._register_crop(image, K, pts, colors, idx, prior, map_frame,
                                           source, margin)
            # the prediction sees (almost) none of the map: LOST now, not after N frames
            lost_note = (f"prior frustum crop has {len(idx)} points < min_cloud_points "
                         f"{p['min_cloud_points']}")
            tracker.lose()
            self.seed_uncertainty = None
        # LOST: back to where it was, before the search (this image's anchor first; an anchor
        # whose crop sees none of the map costs only the crop)
        for stamp, anchor in tracker.recovery_anchors(unlimited=not p["global_search"]):
            idx, _ = self._crop(anchor, K, image.shape, index, widen=False)
            if len(idx) >= p["min_cloud_points"]:
                with self.lock:
                    self.accepted = None   # a re-initialisation, as the search is: the last
                    # accepted pose may be the wrong one that lost the track
                source = (f"recovery {tracker.recovery_tries + 1}, the pose accepted "
                          f"{stamp_s - stamp:.2f} s before")
                return self._register_crop(image, K, pts, colors, idx, anchor, map_frame,
                                           source, p["crop_margin"])
        if not p["global_search"]:
            return None, "", lost_note
        if tracker.state is TrackingState.LOST:
            tracker.begin_search()
        with self.lock:
            self.accepted = None   # a relocalization is a re-initialisation, not a jump
        searched = (pts, colors, index)
        if colors is None and self.search_map is not None and self._paints():
            # the paint carried over from an earlier run: its points are a coloured map
            searched = self.search_map
        if self._view_search_applies(searched[1]):
            out = self._search_views(image, K, *searched, map_frame)
            if out is not None:
                return out
            # the map's views could not be indexed (too large for the position budget):
            # the network's crop search instead
        if not p["network_search"]:
            return None, "", ("no pose to start from: the map has no colours to search by its "
                              "views, and network_search is off (the network's search of a map "
                              "is wrong far more often than right in rooms it never saw); send "
                              "an initial pose, or give the paint of an earlier run "
                              "(map_paint_file)")
        if self.map_crops is None:
            try:
                self.map_crops = localization.grid_crops(pts, p["global_crop_size"],
                                                         p["global_stride"],
                                                         p["min_cloud_points"],
                                                         p["global_max_crops"])
            except ValueError as exc:   # a map too large for the grid the parameters ask
                return None, "", f"global search impossible: {exc}"
        out = search_map(self.registrar, image, K, pts, colors, self.map_crops)
        self.log(f"global search: {out.num_tried} crops in {out.seconds:.1f} s")
        if out.result is None:
            return None, "", f"global search: none of {out.num_tried} map crops registered"
        return out.result, map_frame, (f" (global search, best of {out.num_tried} crops, "
                                       f"{out.seconds:.1f} s)")

    def _aligned_initial_pose(self, image: np.ndarray, K: np.ndarray, external: np.ndarray):
        """``align_initial_pose``: (the initial pose aligned to the map's colours, the note)
        when the alignment confirms it, i.e. moves it less than ``confirm_m`` and
        ``confirm_deg`` (``AlignConfig``); else (None, ''), and the image is registered around
        it. One alignment (0.1-0.3 s) instead of a registration (0.5-1.2 s, during which a
        camera at 10 Hz drops 5-10 images) for a start that was right."""
        if self.map_colors is None or not self.flow.aligner.cfg.enabled:
            return None, ""
        got, out, note = self.flow.align_prediction(image, K, external,
                                                    self._color_view(external, K, image.shape))
        if got is None:
            return None, ""
        moved_m, moved_deg = localization.pose_jump(external, got.T_cam_from_cloud)
        cfg = self.flow.aligner.cfg
        if moved_m >= cfg.confirm_m or moved_deg >= cfg.confirm_deg:
            return None, ""
        got.pose_source = ALIGNED_INITIAL_POSE
        got.pnp_seeding = "the initial pose aligned to the map's colours"
        return got, f" (prior from topic{note})"

    def _view_search_applies(self, colors: np.ndarray | None) -> bool:
        """The global search is the view search: a coloured map, view_search on and the view
        step on (it registers at the hypotheses)."""
        if colors is None or not self.p["view_search"]:
            return False
        view = _SWITCH[self.p["view_matching"]]
        return bool(self.registrar.cfg.view.enabled if view is None else view)

    def _search_views(self, image, K, pts, colors, index, map_frame):
        """The view search (a2si_core/view_search.py): hypotheses from the map's view index
        (built first, once per map and camera), the image registered at the best two as at
        any prior. Returns (result or None, map frame, note) as ``_register_map``, or None
        when the map's views could not be indexed (the caller searches with the network)."""
        t0 = time.monotonic()
        cfg = view_search_config(self.p)
        size = image.shape[:2]
        key = ViewIndex.cache_key(index.key, K, size, cfg)
        matcher = self.registrar.view_matcher()

        def build(progress, cancelled, snapshot):
            # two workers while the node searches (it waits for the index), one while it
            # tracks from a pose found in a partial index (a core for the tracking)
            return ViewIndex.build(pts, colors, K, size, matcher, cfg, key, map_index=index,
                                   spacing=self.flow.spacing, progress=progress, workers=2,
                                   cancelled=cancelled, snapshot=snapshot,
                                   pause=lambda: self.tracker.state is TrackingState.TRACKING)
        views, note = self.view_search.index(key, build, self.p["view_index_cache"], cfg,
                                             self.p["view_index_cache_mb"])
        if views is None and self.view_search.failed(key):
            return None
        if views is None:
            return None, "", note
        features = matcher.image_features(image)
        hypotheses = views.retrieve(features.keypoints, features.descriptors, K)
        still = " (the index is still built)" if views.partial else ""
        searched = f"{views.num_views} views{still}, {time.monotonic() - t0:.1f} s"
        if not hypotheses:
            return None, "", f"view search: no view of the map matched the image ({searched})"
        res = None
        for h in hypotheses[:2]:
            idx, margin = self._crop(h.T_cam_from_map, K, image.shape, index, widen=False)
            if len(idx) < self.p["min_cloud_points"]:
                continue
            res, frame, note = self._register_crop(
                image, K, pts, colors, idx, h.T_cam_from_map, map_frame,
                f"view search, view {h.view} of {searched}: {h.num_inliers} PnP inliers", margin)
            if res.registered:
                return res, frame, note
        if res is None:
            return None, "", (f"view search: no hypothesis's crop holds "
                              f"{self.p['min_cloud_points']} points")
        return res, map_frame, note

    def _crop(self, prior: np.ndarray, K: np.ndarray, shape: tuple, index,
              widen: bool = True) -> tuple[np.ndarray, float]:
        """(map point indices in the frustum at ``prior``, the margin used): ``crop_margin``,
        widened around an /initialpose seed by its uncertainty (``widen``) until a pose is
        accepted."""
        p = self.p
        margin = p["crop_margin"]
        if widen and self.seed_uncertainty is not None:
            margin = frames.prior_crop_margin(
                self.seed_uncertainty, self._seed_extrinsic(), float(K[0, 0]), shape[1],
                0.5 * (p["crop_depth_min"] + p["crop_depth_max"]), margin)
        idx = index.crop(prior, K, shape[:2], p["crop_depth_min"], p["crop_depth_max"], margin)
        return idx, margin

    def _seed_extrinsic(self) -> np.ndarray:
        """T_base_from_camera of the seed's base pose: its own, else the parameters'."""
        if self.seed_extrinsic is not None:
            return self.seed_extrinsic
        return base_from_camera(self.p)

    def _register_crop(self, image, K, pts, colors, idx, prior, map_frame, source, margin):
        """Register ``image`` against the crop ``pts[idx]`` at ``prior`` (in its camera frame,
        and seeding PnP, unless pnp_seeded_iterations is 0: the registrar's tracking config)."""
        p = self.p
        # a crop widened by an initial pose's uncertainty: its rendering is widened as much
        wide = margin > p["crop_margin"]     # (the margin is never below crop_margin)
        res = self.registrar.register(image, K, pts[idx], None if colors is None else colors[idx],
                                      prior=prior, view_match=_SWITCH[p["view_matching"]],
                                      view_first=True, view_spacing=self.flow.spacing,
                                      view_widen=margin if wide else 0.0)
        widened = f", margin {margin:.2f}" if wide else ""
        return res, map_frame, (f" (prior from {source}, crop of {len(idx)} points{widened}; PnP "
                                f"{res.pnp_iterations} iterations, {res.pnp_seeding})")


def _painted_map(points: np.ndarray, paint: MapPaint
             ) -> tuple[np.ndarray, np.ndarray, localization.MapIndex] | None:
    """The painted points of ``points`` as a coloured map with its index, or None when too
    few are painted to crop."""
    painted, colors = paint.painted_cloud(points)
    if len(painted) < paint.cfg.min_view_points:
        return None
    key = localization.map_content_hash(painted) + localization.map_content_hash(colors)
    return painted, colors, localization.MapIndex(painted, key=key)


def _spacing_or_none(points: np.ndarray) -> float | None:
    """The map's point spacing (``map_spacing``), or None for a map without one (all its
    points duplicates): then each crop is measured, and the error there names the problem."""
    try:
        return map_spacing(points)
    except ValueError:
        return None
