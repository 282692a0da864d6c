"""Map mode's optical-flow tracking as the Localizer runs it: the tracks
(``flow_tracking.FlowTracker``), the anchor's correction (``flow_tracking.AnchorCorrection``)
and what feeds it on a worker thread in the node: check registrations, or alignments of
flow poses to a coloured map (``map_alignment.MapAligner``), whose correction replaces the
anchor's; registrations are aligned in the caller's thread (``align``).

The Localizer owns the map and the acceptance gate; it hands this object the crops it
needs and publishes what it returns:

    flow = MapFlow(registrar, FlowConfig(enabled=True), background_checks=True)
    res, T_flow = flow.track(gray, K, prior)     # corrected pose in res, or (None, None)
    note, moved = flow.collect(min_inliers)      # a finished check updates the correction
    if flow.check_due():
        flow.start_check(image, K, T_flow, T_pose, crop_points, crop_colors)
    if flow.align_due():
        flow.start_alignment(gray, K, T_flow, T_pose, (crop, crop_colors))
    out, note, moved = flow.align(image, K, res, (crop, crop_colors))  # res's pose refined
    flow.anchor(gray, K, T, inliers, crop)       # an accepted registration: tracks anew

Poses are ``T_cam_from_map``. ``T_flow`` is the flow's own pose (in which its tracks live);
the published one is ``T_flow @ correction``.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from a2si_core.flow_tracking import AnchorCorrection, FlowConfig, FlowTracker, to_gray
from a2si_core.geometry import invert_transform
from a2si_core.localization import pose_jump
from a2si_core.map_alignment import AlignConfig, Alignment, MapAligner, map_spacing
from a2si_core.pose_solver import InlineExecutor
from a2si_core.registrar import RegistrationResult


class MapFlow:
    """Tracks, correction and checks of one map-mode Localizer (its inference thread)."""

    def __init__(self, registrar, cfg: FlowConfig, background_checks: bool = False,
                 align_cfg: AlignConfig | None = None):
        """``background_checks``: check registrations run on a worker thread while the next
        images are tracked (the node: a check costs a registration, ~0.5 s, which would hold
        up the camera's images); False = in ``start_check`` itself, so an offline run does not
        depend on timing (the corrections are the same, applied a few images sooner).
        ``align_cfg``: the alignment to a coloured map (off when None)."""
        self.registrar = registrar
        self.tracks = FlowTracker(cfg)
        self.correction = AnchorCorrection(cfg)
        self.aligner = MapAligner(align_cfg)
        # the map's point spacing (``map_spacing``), measured on the first crop aligned; the
        # Localizer sets None with each new map
        self.spacing: float | None = None
        self._pool = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="a2si-check")
                      if background_checks else InlineExecutor())
        # a check or alignment in flight: (its future, T_flow of its image, its anchor)
        self._job: tuple | None = None
        self._anchor_id = 0
        # the flow's pose comes from an alignment to the map's colours (its anchor's, or an
        # alignment's correction), and no alignment failed since: no checks (``check_due``)
        self.aligned = False
        # alignments of flow poses finished so far (aligned or not): a painted map is painted
        # further after each (a2si_core.localizer)
        self.alignments = 0
        self.reset()

    @property
    def cfg(self) -> FlowConfig:
        """The flow's settings (new values take effect at once)."""
        return self.tracks.cfg

    @cfg.setter
    def cfg(self, cfg: FlowConfig) -> None:
        self.tracks.cfg = self.correction.cfg = cfg

    def reset(self) -> None:
        """No tracks and no correction; a check still in flight is ignored when it ends."""
        self.tracks.reset()
        self.correction.reset()
        self.D = np.eye(4)          # the anchor's correction: published = T_flow @ D
        self.images = 0             # flow poses since the last check began
        self.unaligned = 0          # flow poses since the tracks were anchored or aligned
        self._anchor_id += 1

    def track(self, gray: np.ndarray, K: np.ndarray, prior: np.ndarray | None):
        """(the flow's RegistrationResult with the corrected pose, T_flow) for the next image,
        or (None, None) when the flow gives no pose; ``prior`` is a predicted published
        pose."""
        seed = None if prior is None else prior @ invert_transform(self.D)
        res = self.tracks.track(gray, K, seed)
        if res is None:
            return None, None
        T_flow = res.T_cam_from_cloud
        res.T_cam_from_cloud = T_flow @ self.D
        return res, T_flow

    def anchor(self, gray: np.ndarray, K: np.ndarray, T: np.ndarray, inliers: np.ndarray,
               crop: np.ndarray, aligned: bool = False) -> None:
        """An accepted pose ``T`` of ``gray`` (a registration's, or ``aligned`` to the map's
        colours): tracks anew from its ``inliers`` (map points) and the corners of ``crop``
        (the map in view), no correction."""
        self.reset()
        self.aligned = aligned
        self.tracks.anchor(gray, K, T, inliers, crop)

    def align(self, image: np.ndarray, K: np.ndarray, res, view: tuple
              ) -> tuple[Alignment | None, str, float]:
        """Refine ``res.T_cam_from_cloud`` (a registration of ``image``, RGB or grey, or a
        prediction) in place by aligning ``image`` to ``view`` = (map points in view, their
        colours or None); a flow pose's alignment is ``start_alignment``'s. Returns (the alignment, or None when not aligned; the note for the outcome's
        message; how far (m) it moved the pose). Nothing while it is off or the map has no
        colours."""
        points, colors = view
        if not self.aligner.cfg.enabled or colors is None or len(points) < 2:
            return None, "", 0.0
        if self.spacing is None:
            self.spacing = map_spacing(points)
        T = res.T_cam_from_cloud
        out = self.aligner.align(to_gray(image), K, T, points, colors, self.spacing)
        if not out.aligned:
            self.aligned = False
            return None, f"; not aligned to the map's colours: {out.reason}", 0.0
        moved, _ = pose_jump(T, out.T_cam_from_map)
        res.T_cam_from_cloud = out.T_cam_from_map
        # the gate's inlier floor is evidence that the pose is right: the alignment's inliers
        # are such evidence too (a pose a metre off does not align), so the stronger counts
        res.num_inliers = max(res.num_inliers, out.num_inliers)
        res.inlier_ratio = max(res.inlier_ratio, out.num_inliers / max(out.num_followed, 1))
        return out, (f"; aligned to the map's colours ({out.num_inliers} inliers, moved "
                     f"{moved:.2f} m)"), moved

    def align_prediction(self, image: np.ndarray, K: np.ndarray, T_predicted: np.ndarray,
                         view: tuple) -> tuple[RegistrationResult | None, Alignment | None, str]:
        """The network gave no pose, or one the gate refuses: (a registered result of
        ``T_predicted`` aligned to the map's colours, the alignment, its note), or (None,
        None, note) when it does not align."""
        res = RegistrationResult.without_matches(True, T_predicted)
        out, note, _ = self.align(image, K, res, view)
        if out is None:
            return None, None, note
        res.pixels, res.points = out.pixels, out.points
        res.scores, res.inliers = np.ones(len(out.points)), np.ones(len(out.points), bool)
        res.timings_ms = {"alignment": out.ms, "total": out.ms}
        res.pnp_seeding = "the prediction aligned to the map's colours"
        return res, out, note

    def align_due(self) -> bool:
        """Count this flow pose; True when it is the alignment ``interval``-th since the
        tracks were anchored or the last alignment began (a failed one is tried again
        ``interval`` images later, not at every image) and no check or alignment is in
        flight."""
        self.unaligned += 1
        interval = self.aligner.cfg.interval
        return self.aligner.cfg.enabled and bool(interval) and self.unaligned >= interval \
            and self._job is None

    def start_alignment(self, gray: np.ndarray, K: np.ndarray, T_flow: np.ndarray,
                        T_pose: np.ndarray, view: tuple) -> bool:
        """Align ``gray`` at its published pose ``T_pose`` to ``view`` = (map points in view,
        their colours or None), on the worker thread like a check (an alignment costs
        40-100 ms, several camera images at 30 Hz); ``collect`` takes the result: the
        correction becomes the alignment's own, ``T_true ~ T_flow @ D``. Returns whether it
        started (not without colours)."""
        self.unaligned = 0
        points, colors = view
        if colors is None or len(points) < 2:
            return False
        if self.spacing is None:
            self.spacing = map_spacing(points)
        future = self._pool.submit(self.aligner.align, gray, K, T_pose, points, colors,
                                   self.spacing)
        self._job = (future, T_flow, self._anchor_id)
        return True

    @property
    def needs_tracks(self) -> bool:
        """Fewer tracks than ``min_tracks``: ``add_tracks`` at the next flow pose."""
        return len(self.tracks.points) < self.cfg.min_tracks

    def add_tracks(self, gray: np.ndarray, K: np.ndarray, T_flow: np.ndarray,
                   crop: np.ndarray) -> None:
        """New tracks at the flow's own pose (map points of ``crop`` at image corners)."""
        self.tracks.anchor(gray, K, T_flow, np.zeros((0, 3)), crop)

    def check_due(self) -> bool:
        """Count this flow pose; True when it is the ``check_interval``-th since the last check
        began, none is in flight, and the tracks are not anchored at an aligned pose: while
        alignments succeed they correct the anchor themselves, and a check (a registration on
        the other core) would slow the next alignment and be discarded by it."""
        self.images += 1
        return bool(self.cfg.check_interval) and self.images >= self.cfg.check_interval \
            and self._job is None and not self.aligned

    def start_check(self, image: np.ndarray, K: np.ndarray, T_flow: np.ndarray,
                    T_pose: np.ndarray, crop: np.ndarray, colors: np.ndarray | None) -> None:
        """Register ``image`` against ``crop`` (the map around the published pose ``T_pose``,
        its prior); ``collect`` takes the result."""
        self.images = 0
        future = self._pool.submit(self.registrar.register, image, K, crop, colors,
                                   prior=T_pose, view_spacing=self.spacing)
        self._job = (future, T_flow, self._anchor_id)

    def collect(self, min_inliers: int, wait: bool = False) -> tuple[str, float]:
        """Take a finished check (``wait``: wait for one in flight; the registrar is not
        reentrant, so call it before any other registration) into the correction. Returns
        (the note for the outcome's message, how far (m) the correction moved the pose)."""
        job = self._job
        if job is None or not (wait or job[0].done()):
            return "", 0.0
        self._job = None
        future, T_flow, anchor = job
        try:
            reg = future.result()
        except ValueError as exc:         # the registrar refused the crop (InputError)
            return f"; check: refused: {exc}", 0.0
        if anchor != self._anchor_id:
            return "", 0.0                # the tracks it checked are gone
        if isinstance(reg, Alignment):
            return self._aligned(reg, T_flow)
        if not reg.registered or reg.num_inliers < min_inliers:
            return "; check: not registered", 0.0
        self.correction.add(T_flow, reg.T_cam_from_cloud)
        before = T_flow @ self.D
        self.D, support = self.correction.estimate(T_flow)
        moved, _ = pose_jump(before, T_flow @ self.D)
        total = len(self.correction.samples)
        if not support:
            return (f"; check: registered, no {self.cfg.correction_support} of {total} "
                    f"registrations agree"), 0.0
        return (f"; check: registered, the correction from {support} of {total} "
                f"registrations moved the pose {moved:.2f} m"), moved

    def _aligned(self, out: Alignment, T_flow: np.ndarray) -> tuple[str, float]:
        """A finished alignment of an image the flow posed at ``T_flow``: its correction
        replaces the anchor's (and is the sample later checks are compared with)."""
        self.alignments += 1
        if not out.aligned:
            self.aligned = False          # the checks resume
            return f"; not aligned to the map's colours: {out.reason}", 0.0
        before = T_flow @ self.D
        self.D = invert_transform(T_flow) @ out.T_cam_from_map
        self.correction.reset(self.D)
        self.aligned = True
        moved, _ = pose_jump(before, T_flow @ self.D)
        return (f"; aligned to the map's colours ({out.num_inliers} inliers), the correction "
                f"moved the pose {moved:.2f} m"), moved
