"""The baseline's geometric augmentation of a training pair: the cloud moved and thinned, the
ground truth moved with it."""
from __future__ import annotations

import cv2
import numpy as np

from a2si_core.geometry import invert_transform, make_transform, transform_points
from a2si_core.train.config import AugmentConfig


def augment_pair(points: np.ndarray, T_cam_from_cloud: np.ndarray, rng: np.random.Generator,
                 cfg: AugmentConfig, colors: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The baseline's cloud augmentation; returns (points', T_cam_from_cloud', colors')
    consistent.

    points' = R (p - c) + c + t (+ jitter), c the cloud centre, R a rotation by at most
    ``max_rotation_deg`` about a random axis, t ~ N(0, translation_std^2) per axis; the GT
    becomes ``T_cam_from_cloud @ inv(A)`` with A that rigid motion. At most ``max_points``
    points are kept at random, first; ``colors`` ((N,3) per point, or None) keep the same
    rows. The random draws do not depend on ``colors``.
    """
    points = np.asarray(points, dtype=np.float32)
    if len(points) > cfg.max_points:
        keep = np.sort(rng.choice(len(points), cfg.max_points, replace=False))
        points = points[keep]
        if colors is not None:
            colors = colors[keep]
    if not cfg.enabled:
        return points, T_cam_from_cloud, colors
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    angle = np.radians(rng.uniform(0.0, cfg.max_rotation_deg))
    R, _ = cv2.Rodrigues(axis * angle)
    c = points.astype(np.float64).mean(axis=0)
    t = rng.normal(0.0, cfg.translation_std, size=3)
    A = make_transform(R, c - R @ c + t)
    out = transform_points(A, points.astype(np.float64))
    out += rng.uniform(-cfg.jitter, cfg.jitter, size=out.shape)
    return out.astype(np.float32), T_cam_from_cloud @ invert_transform(A), colors
