"""The pose from one frame's fine correspondences and fine features (after the network).

``PoseSolver(cfg, tracking).solve(outputs, K_net, pixels, points, scores, prior, ...)`` runs
PnP (seeded by a prior the matches agree with, ``a2si_core.tracking``), then at most one
second hypothesis - the prior itself (``tracking.prior_use="hypothesis"``) or the whole-image
matches' pose (``pnp.global_hypothesis``) - each refined by guided re-matching
(``a2si_core.guided``) and the one the fine image features agree with best kept
(``a2si_core.verification.dense_agreement``); or, with ``tracking.prior_use="direct"``, the
prior refined by guided re-matching alone when the matches agree with the result. Every pose
step is held to PnP's own rules (``guided_result``). ``timings`` gets "pnp", "global",
"guided", "verify" and "direct" as they run. Pixels are at the network's resolution (``K_net``),
points in the cloud's frame.
"""
from __future__ import annotations

import dataclasses
import time
from concurrent.futures import Executor, Future

import cv2
import numpy as np

from a2si_core.config import ModelConfig
from a2si_core.geometry import is_rigid
from a2si_core.guided import refine_pose_guided
from a2si_core.pnp import PnPResult, reprojection_errors, solve_pnp
from a2si_core.tracking import (PnPSeeding, TrackingConfig, agrees, prior_agreement,
                                seeded_pnp)
from a2si_core.verification import dense_agreement, global_matches


class PoseSolver:
    """The pose steps after matching, with one model config and one tracking config."""

    def __init__(self, cfg: ModelConfig, tracking: TrackingConfig,
                 pool: Executor | None = None):
        """``pool``: where the first of two hypotheses is refined while this thread computes
        (and refines) the second; they do not depend on each other, and numpy, scipy's solver
        core and torch release the GIL, so on two cores the second costs little wall time.
        None: one after the other (the same poses)."""
        self.cfg, self.tracking = cfg, tracking
        self._pool = pool or InlineExecutor()

    def solve(self, outputs, K_net: np.ndarray, pixels_net: np.ndarray, points_m: np.ndarray,
              scores: np.ndarray, prior: np.ndarray | None, global_hypothesis: bool,
              timings: dict[str, float]
              ) -> tuple[PnPResult, PnPSeeding, np.ndarray, np.ndarray, np.ndarray]:
        """The pose from the fine correspondences (``pixels_net`` (M, 2) at the network's
        resolution, ``points_m`` (M, 3), ``scores`` (M,)) and the fine features in
        ``outputs``: PnP (seeded by an agreeing ``prior``), then one of the second hypotheses
        (``tracking.prior_use``'s prior, or the whole-image one) or guided re-matching alone.
        Returns (pose, seeding, and the correspondences the result's inliers index: both sets
        when the whole-image hypothesis ran)."""
        use = self.tracking.prior_use if prior is not None else "seed"
        if use == "direct":
            direct = self._direct(prior, outputs, K_net, pixels_net, points_m, timings)
            if direct is not None:
                return (*direct, pixels_net, points_m, scores)
        t0 = time.perf_counter()
        pnp, seeding = seeded_pnp(pixels_net, points_m, K_net, self.cfg.pnp, prior,
                                  self.tracking)
        timings["pnp"] = 1000.0 * (time.perf_counter() - t0)
        if seeding.use_prior:
            # an agreeing prior is already a hypothesis independent of the patch matches
            pnp = self._refined(pnp, outputs, K_net, pixels_net, points_m, timings,
                                rounds=self.cfg.pnp.guided_seeded_rounds)
        elif use == "hypothesis":
            hypotheses = [r.T_cam_from_cloud for r in (pnp,) if r.registered] + [prior]
            best = self._choose(hypotheses, outputs, K_net, timings)
            pnp = guided_result(best, pixels_net, points_m, K_net, self.cfg)
        elif global_hypothesis:
            pnp, pixels_net, points_m, scores = self.with_global_hypothesis(
                pnp, outputs, K_net, pixels_net, points_m, scores, timings)
        else:
            pnp = self._refined(pnp, outputs, K_net, pixels_net, points_m, timings)
        return pnp, seeding, pixels_net, points_m, scores

    def guided(self, T: np.ndarray, outputs, K_net: np.ndarray, rounds: int = 0) -> np.ndarray:
        """``T`` after guided re-matching (``a2si_core.guided``), over the last ``rounds``
        radii of ``pnp.guided_radii`` (0: all)."""
        cfg = self.cfg.pnp
        if rounds < 0:
            raise ValueError(f"pnp.guided_seeded_rounds must be >= 0, got {rounds}")
        if 0 < rounds < len(cfg.guided_radii):
            cfg = dataclasses.replace(cfg, guided_radii=cfg.guided_radii[-rounds:])
        T, _ = refine_pose_guided(T, outputs.img_feats_f, outputs.img_coords_f,
                                  outputs.pcd_feats_f, outputs.pcd_points_f, K_net,
                                  self.cfg.image.fine_stride, cfg)
        return T

    def _refined(self, pnp: PnPResult, outputs, K_net: np.ndarray, pixels_net: np.ndarray,
                 points_m: np.ndarray, timings: dict[str, float], rounds: int = 0) -> PnPResult:
        """PnP's pose after guided re-matching (when on and registered; ``rounds`` as in
        ``guided``), held to PnP's rules."""
        if not (pnp.registered and self.cfg.pnp.guided):
            return pnp
        t0 = time.perf_counter()
        T = self.guided(pnp.T_cam_from_cloud, outputs, K_net, rounds)
        timings["guided"] = 1000.0 * (time.perf_counter() - t0)
        return guided_result(T, pixels_net, points_m, K_net, self.cfg)

    def _direct(self, prior: np.ndarray, outputs, K_net: np.ndarray, pixels_net: np.ndarray,
                points_m: np.ndarray, timings: dict[str, float]
                ) -> tuple[PnPResult, PnPSeeding] | None:
        """``tracking.prior_use="direct"``: the prior refined by guided re-matching, no PnP;
        None (the frame then runs as without it) unless the matches agree with the refined pose
        as ``tracking.agrees`` requires of a prior that seeds PnP."""
        t0 = time.perf_counter()
        T = self.guided(prior, outputs, K_net) if self.cfg.pnp.guided else prior
        timings["direct"] = 1000.0 * (time.perf_counter() - t0)
        result = guided_result(T, pixels_net, points_m, K_net, self.cfg)
        agreeing = prior_agreement(T, pixels_net, points_m, K_net,
                                   self.tracking.agree_reprojection_px)
        if not (result.registered and agrees(agreeing, len(pixels_net), self.tracking)):
            return None
        share = agreeing / len(pixels_net)
        return result, PnPSeeding(0, True, f"prior refined directly: {agreeing} matches agree "
                                           f"({share:.0%})")

    def _choose(self, hypotheses: list[np.ndarray], outputs, K_net: np.ndarray,
                timings: dict[str, float]) -> np.ndarray:
        """The hypothesis (each refined by guided re-matching when on) whose projection the
        fine image features agree with best (``verification.dense_agreement``)."""
        cfg = self.cfg.pnp
        t0 = time.perf_counter()
        if cfg.guided:
            first = self._pool.submit(self.guided, hypotheses[0], outputs, K_net)
            rest = [self.guided(T, outputs, K_net) for T in hypotheses[1:]]
            hypotheses = [first.result()] + rest
        timings["guided"] = 1000.0 * (time.perf_counter() - t0)
        return self._pick(hypotheses, outputs, K_net, timings)

    def _pick(self, hypotheses: list[np.ndarray], outputs, K_net: np.ndarray,
              timings: dict[str, float]) -> np.ndarray:
        """The (refined) hypothesis the fine image features agree with best; the first of
        equals."""
        cfg = self.cfg.pnp
        t1 = time.perf_counter()
        agreement = [dense_agreement(T, outputs.img_feats_f, outputs.pcd_feats_f,
                                     outputs.pcd_points_f, K_net, self.cfg.image.fine_stride, cfg)
                     for T in hypotheses]
        timings["verify"] = 1000.0 * (time.perf_counter() - t1)
        return hypotheses[int(np.argmax(agreement))]

    def with_global_hypothesis(self, pnp: PnPResult, outputs, K_net: np.ndarray,
                               pixels_net: np.ndarray, points_m: np.ndarray, scores: np.ndarray,
                               timings: dict[str, float]
                               ) -> tuple[PnPResult, np.ndarray, np.ndarray, np.ndarray]:
        """The patch matches' pose against the global matches' (``a2si_core.verification``):
        each refined (guided re-matching when on), the one with the higher dense agreement
        kept. The correspondences become both sets (the result's pixels, points, scores and
        inliers cover them), and the kept pose must have ``min_inliers`` among them."""
        cfg = self.cfg.pnp
        # PnP's pose is refined on the worker while the global matches and their pose are
        # computed here (the two do not depend on each other)
        first = (self._pool.submit(self.guided, pnp.T_cam_from_cloud, outputs, K_net)
                 if pnp.registered and cfg.guided else None)
        t0 = time.perf_counter()
        g_pixels, g_points, g_scores = global_matches(
            outputs.img_feats_f, outputs.img_coords_f, outputs.pcd_feats_f, outputs.pcd_points_f,
            cfg)
        g_pnp = solve_pnp(g_pixels, g_points, K_net,
                          dataclasses.replace(cfg, iterations=cfg.global_iterations))
        timings["global"] = 1000.0 * (time.perf_counter() - t0)
        pixels_all = np.concatenate([pixels_net, g_pixels])
        points_all = np.concatenate([points_m, g_points])
        scores_all = np.concatenate([scores, g_scores])
        t1 = time.perf_counter()
        hypotheses = []
        if pnp.registered:
            hypotheses.append(first.result() if first is not None else pnp.T_cam_from_cloud)
        if g_pnp.registered:
            hypotheses.append(self.guided(g_pnp.T_cam_from_cloud, outputs, K_net)
                              if cfg.guided else g_pnp.T_cam_from_cloud)
        # wall time once the global pose is known (PnP's refinement overlapped "global")
        timings["guided"] = 1000.0 * (time.perf_counter() - t1)
        if not hypotheses:
            none = np.zeros(len(pixels_all), bool)
            return (PnPResult(False, np.eye(4), none, pnp.reason + "; global matches: " +
                              g_pnp.reason), pixels_all, points_all, scores_all)
        best = self._pick(hypotheses, outputs, K_net, timings)
        return (guided_result(best, pixels_all, points_all, K_net, self.cfg), pixels_all,
                points_all, scores_all)


def guided_result(T: np.ndarray, pixels_net: np.ndarray, points_m: np.ndarray, K_net: np.ndarray,
                  cfg: ModelConfig) -> PnPResult:
    """The guided pose with its inliers among the correspondences, held to PnP's own rules: a
    rigid, finite pose that at least ``pnp.min_inliers`` of them agree with."""
    if not (np.isfinite(T).all() and is_rigid(T)):
        return PnPResult(False, np.eye(4), np.zeros(len(pixels_net), bool),
                         "guided re-matching returned a non-rigid pose")
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    inliers = reprojection_errors(pixels_net, points_m, K_net, rvec, T[:3, 3]
                                  ) < cfg.pnp.reprojection_error
    n = int(inliers.sum())
    if n < cfg.pnp.min_inliers:
        step = "guided re-matching" if cfg.pnp.guided else "the choice of hypothesis"
        return PnPResult(False, np.eye(4), inliers, f"too few PnP inliers after {step}: "
                                                    f"{n} < {cfg.pnp.min_inliers}")
    return PnPResult(True, T, inliers, "")


class InlineExecutor(Executor):
    """An executor that runs each call at once, in the caller's thread."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        """``fn(*args, **kwargs)`` now; its result (or exception) in a done future."""
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:   # delivered by future.result(), as a pool would
            future.set_exception(exc)
        return future
