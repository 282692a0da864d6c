"""One image of an evaluated bag and what became of it (``FrameRecord``), scored against the
bag's ``/ground_truth/pose``; shared by the offline and live evaluations of ``a2si-bag-eval``.

A frame is *registered* when a pose came out, and *successful* when that pose's RMSE over the
frame's cloud (of a map: the part in the ground-truth frustum) is < 10 cm (a2si_core.metrics).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from a2si_core.geometry import invert_transform
from a2si_core.localization import frustum_mask
from a2si_core.metrics import evaluate_pair
from bags.convert import MAP_FRAME
from bags.replay import BagFrame

RMSE_DEPTH_RANGE = (0.1, 6.0)     # map mode: the GT-frustum crop the RMSE is taken over (m)


@dataclass
class FrameRecord:
    """One image of the bag and what became of it."""
    frame: int                    # position of the image in the bag
    stamp_ns: int
    t_s: float                    # seconds since the bag's first image
    status: str                   # "registered" | "late" | "failed" | "dropped"
    success: bool                 # registered and RMSE < 10 cm
    rmse_m: float
    rre_deg: float
    rte_m: float
    latency_ms: float             # offline: registration wall time; live: publish -> first answer
    pose_latency_ms: float        # live: publish -> pose (a late one's is later); NaN: no pose
    num_inliers: int              # PnP inliers (live: from the node's report; -1 unknown)
    reason: str
    gt_x: float                   # camera centre in the map frame (ground truth)
    gt_y: float
    gt_z: float
    est_x: float                  # camera centre in the map frame (estimate), NaN if none
    est_y: float
    est_z: float


# The statuses of a record with a pose.
POSED = ("registered", "late")
# The reason of a "late" record (live): answered as dropped at once, then posed when the
# flow caught up through it after a slow registration (the node's publish_caught_up).
LATE = "late: answered as dropped, then posed when the flow caught up through it"


def map_from_cloud(static: dict, cloud_frame: str) -> np.ndarray:
    """T_map_from_cloud from the bag's /tf_static (identity for the map itself)."""
    if cloud_frame == MAP_FRAME:
        return np.eye(4)
    T = static.get((MAP_FRAME, cloud_frame))
    if T is None:
        warnings.warn(f"/tf_static has no {MAP_FRAME} -> {cloud_frame}; plotted in its own frame")
        return np.eye(4)
    return T


def _rmse_points(f: BagFrame) -> np.ndarray:
    """The cloud the RMSE is taken over: a fragment whole; of a map, the part the camera
    sees at its ground-truth pose (a whole map would weigh rooms the camera never saw)."""
    if f.cloud_frame != MAP_FRAME:
        return f.points
    mask = frustum_mask(f.points, f.T_cam_from_cloud_gt, f.K, f.image.shape[:2],
                        RMSE_DEPTH_RANGE[0], RMSE_DEPTH_RANGE[1], 0.0)
    return f.points[mask] if mask.any() else f.points


def frame_record(i: int, f: BagFrame, t0: int, T_est: np.ndarray | None, status: str,
                 latency_ms: float, num_inliers: int, reason: str,
                 T_map_from_cloud: np.ndarray,
                 pose_latency_ms: float | None = None) -> FrameRecord:
    """Image ``i`` of the bag (``f``) scored: ``T_est`` (T_cam_from_cloud, None = no pose)
    against its ground truth; camera centres in the map frame through ``T_map_from_cloud``;
    ``t0`` is the first image's stamp; ``pose_latency_ms`` None: ``latency_ms`` when posed.
    No ground truth is a ``ValueError``."""
    nan = math.nan
    if f.T_cam_from_cloud_gt is None:
        raise ValueError(f"image {i} (stamp {f.stamp_ns}) has no /ground_truth/pose in its "
                         f"cloud frame '{f.cloud_frame}'")
    rec = evaluate_pair("bag", str(i), f.T_cam_from_cloud_gt, _rmse_points(f), T_est=T_est)
    gt_c = (T_map_from_cloud @ invert_transform(f.T_cam_from_cloud_gt))[:3, 3]
    est_c = ((T_map_from_cloud @ invert_transform(T_est))[:3, 3] if T_est is not None
             else np.full(3, nan))
    return FrameRecord(frame=i, stamp_ns=f.stamp_ns, t_s=(f.stamp_ns - t0) / 1e9,
                       status=status, success=bool(rec["RR"] > 0), rmse_m=rec["RMSE"],
                       rre_deg=rec["RRE"], rte_m=rec["RTE"], latency_ms=latency_ms,
                       pose_latency_ms=(pose_latency_ms if pose_latency_ms is not None else
                                        latency_ms if T_est is not None else nan),
                       num_inliers=num_inliers, reason=reason,
                       gt_x=gt_c[0], gt_y=gt_c[1], gt_z=gt_c[2],
                       est_x=est_c[0], est_y=est_c[1], est_z=est_c[2])
