"""The acceptance gate of a registered pose (the node's ``min_inliers``, ``min_inlier_ratio``
and jump parameters), a pure function: the Localizer calls it for every registration and
optical-flow pose, with the last accepted pose as the jump reference."""
from __future__ import annotations

from a2si_core.localization import pose_jump


def rejection(p: dict, res, cloud_frame: str, stamp_ns: int, accepted: tuple | None,
              slack: tuple[float, float] | None = None) -> str:
    """'' when ``res`` (``num_inliers``, ``inlier_ratio``, ``T_cam_from_cloud``) is
    acceptable under the parameters ``p``, else why not: too few inliers, too low a ratio, or
    an implausible jump from ``accepted`` ((stamp_ns, T_cam_from_cloud, frame) of the last
    accepted pose or of an external prior, or None), which counts only in the same frame
    within ``jump_timeout``. ``slack`` (m, deg) widens the jump limits by how uncertain the
    reference is (a prior's covariance; a registered pose has none). A pose from the view
    step (``res.pose_source == "view"``) is judged by the view step's PnP inliers, and the
    inlier ratio, a property of the network's matches, does not apply to it."""
    inliers = pose_inliers(res)
    if inliers < p["min_inliers"]:
        return f"{inliers} inliers < min_inliers {p['min_inliers']}"
    if not _from_view(res) and res.inlier_ratio < p["min_inlier_ratio"]:
        return f"inlier ratio {res.inlier_ratio:.3f} < min_inlier_ratio {p['min_inlier_ratio']}"
    if accepted is None or accepted[2] != cloud_frame:
        return ""
    gap = (stamp_ns - accepted[0]) * 1e-9
    if gap > p["jump_timeout"]:
        return ""
    dt, dr = pose_jump(accepted[1], res.T_cam_from_cloud)
    slack_m, slack_deg = slack or (0.0, 0.0)
    extra = f" + the prior's uncertainty {slack_m:.2f} m" if slack_m else ""
    if p["max_translation_jump"] > 0 and dt > p["max_translation_jump"] + slack_m:
        return (f"implausible jump of {dt:.2f} m > max_translation_jump "
                f"{p['max_translation_jump']}{extra}")
    reach = p["max_speed"] * abs(gap) + p["jump_noise"] + slack_m
    if p["max_speed"] > 0 and dt > reach:
        return (f"implausible jump of {dt:.2f} m in {gap:.2f} s > max_speed {p['max_speed']} "
                f"m/s x time + jump_noise {p['jump_noise']} m{extra}")
    if p["max_rotation_jump"] > 0 and dr > p["max_rotation_jump"] + slack_deg:
        return (f"implausible turn of {dr:.1f} deg > max_rotation_jump "
                f"{p['max_rotation_jump']}" + (f" + {slack_deg:.1f}" if slack_deg else ""))
    return ""


def pose_inliers(res) -> int:
    """The correspondences that support ``res``'s pose: the view step's PnP inliers when the
    pose is its (a2si_core/view_matching.py), else the network's."""
    return int(res.view_inliers) if _from_view(res) else int(getattr(res, "num_inliers", 0))


def _from_view(res) -> bool:
    # results of other sources (optical flow, stand-ins) have no pose_source: the network's
    return getattr(res, "pose_source", "network") == "view"

