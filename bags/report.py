"""Reporting of ``a2si-bag-eval``: the summary (RR, RRE/RTE over successful frames, latency),
its printout, the per-frame CSV, the top-view trajectory plot (ground truth vs estimate) and
the error-over-time plot."""
from __future__ import annotations

import csv
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from a2si_core.metrics import RR_THRESHOLD
from bags.records import POSED, FrameRecord

TRAJECTORY_MARGIN_M = 1.0         # trajectory plot: view = ground-truth extent + this margin
# The answer time of issue 19's live target: an image gets a pose or an explicit answer
# (rejection, failure, drop) within this many ms of its publication.
ANSWER_MS = 150.0


def _stats(values) -> tuple[float, float]:
    """(mean, median) of the non-NaN values; NaNs when there are none."""
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=np.float64)
    return (float(v.mean()), float(np.median(v))) if len(v) else (math.nan, math.nan)


def summarize(records: list[FrameRecord], live: bool, extras: dict | None = None) -> dict:
    """The summary of one evaluation: counts, pose fraction, RR, RRE/RTE mean and median over
    the successful frames (late poses included), latency mean/median/p90 of the images the
    node processed (posed or failed; not the drops it answered at once, nor their late poses,
    whose count and median latency are given apart), the share of images answered first (a
    pose, a failure or a drop) within ``ANSWER_MS``; ``extras`` (live: the node's counts,
    replay time...) merged in."""
    n = len(records)
    ok = [r for r in records if r.success]
    registered = sum(r.status in POSED for r in records)
    rre_mean, rre_median = _stats(r.rre_deg for r in ok)
    rte_mean, rte_median = _stats(r.rte_m for r in ok)
    lats = [r.latency_ms for r in records
            if r.status in ("registered", "failed") and not math.isnan(r.latency_ms)]
    _, late_median = _stats(r.pose_latency_ms for r in records if r.status == "late")
    answered = sum(r.latency_ms <= ANSWER_MS for r in records if not math.isnan(r.latency_ms))
    lat_mean, lat_median = _stats(lats)
    out = {
        "mode": "live" if live else "offline",
        "frames": n,
        "registered": registered,
        "successful": len(ok),
        "pose_fraction": registered / n if n else math.nan,
        "RR": len(ok) / n if n else math.nan,
        "RR_threshold_m": RR_THRESHOLD,
        "RRE_mean": rre_mean, "RRE_median": rre_median,
        "RTE_mean": rte_mean, "RTE_median": rte_median,
        "failed": sum(r.status == "failed" for r in records),
        "dropped": sum(r.status == "dropped" for r in records),
        "late": sum(r.status == "late" for r in records),
        "late_pose_ms_median": late_median,
        "latency_ms_mean": lat_mean, "latency_ms_median": lat_median,
        "latency_ms_p90": float(np.percentile(lats, 90)) if lats else math.nan,
        f"answered_within_{ANSWER_MS:.0f}ms": answered / n if n else math.nan,
    }
    out.update(extras or {})
    return out


def write_csv(records: list[FrameRecord], path: Path) -> None:
    """One row per frame, the ``FrameRecord`` fields as columns."""
    names = list(FrameRecord.__dataclass_fields__)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        for r in records:
            w.writerow(asdict(r))


def _top_view_axes(records: list[FrameRecord]) -> tuple[np.ndarray, list[str]]:
    """Two axes of the map spanning the plane of largest GT motion (a hand-held or robot
    trajectory is mostly horizontal), as a (3,2) basis with labels."""
    gt = np.array([[r.gt_x, r.gt_y, r.gt_z] for r in records])
    if len(gt) < 3:
        return np.eye(3)[:, :2], ["x (m)", "y (m)"]
    _, _, Vt = np.linalg.svd(gt - gt.mean(0), full_matrices=False)
    return Vt[:2].T, ["trajectory axis 1 (m)", "trajectory axis 2 (m)"]


def trajectory_view(gt: np.ndarray, est: np.ndarray):
    """The top view's box and where to draw each estimate: (lo (2,), hi (2,), shown (N,2),
    outside (N,) bool). The box follows the ground truth (plus a margin), so one estimate
    tens of metres off does not shrink the true path to a dot; an estimate outside it is
    drawn where the segment ground truth -> estimate leaves the box (direction kept).
    ``est`` rows of NaN (no pose) stay NaN."""
    centre = (gt.min(0) + gt.max(0)) / 2
    half = float(np.max(gt.max(0) - gt.min(0))) / 2 + TRAJECTORY_MARGIN_M
    lo, hi = centre - half, centre + half
    with np.errstate(invalid="ignore"):
        outside = np.any((est < lo) | (est > hi), axis=1)
    shown = est.copy()
    for i in np.flatnonzero(outside):
        d = est[i] - gt[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d > 0, (hi - gt[i]) / d, np.where(d < 0, (lo - gt[i]) / d, np.inf))
        shown[i] = gt[i] + min(float(t.min()), 1.0) * d
    return lo, hi, shown, outside


def write_plots(records: list[FrameRecord], out_dir: Path, title: str) -> tuple[Path, Path]:
    """``out_dir``/trajectory.png (top view, ground truth vs estimates) and
    ``out_dir``/errors.png (RRE and RTE over bag time, frames without a pose marked);
    returns both paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    basis, labels = _top_view_axes(records)
    gt = np.array([[r.gt_x, r.gt_y, r.gt_z] for r in records]) @ basis
    est = np.array([[r.est_x, r.est_y, r.est_z] for r in records]) @ basis
    ok = np.array([r.success for r in records])
    has = np.array([r.status in POSED for r in records])

    lo, hi, shown, outside = trajectory_view(gt, np.where(has[:, None], est, np.nan))

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt[:, 0], gt[:, 1], "-", color="0.3", lw=1.5, label="ground truth")
    ax.scatter(gt[:, 0], gt[:, 1], s=8, color="0.3")
    for i in np.flatnonzero(has):
        ax.plot([gt[i, 0], shown[i, 0]], [gt[i, 1], shown[i, 1]], "-", color="0.75", lw=0.6)
    ax.scatter(shown[ok, 0], shown[ok, 1], s=18, color="tab:green",
               label="estimate (RMSE < 10 cm)")
    ax.scatter(shown[has & ~ok & ~outside, 0], shown[has & ~ok & ~outside, 1], s=18,
               color="tab:red", marker="x", label="estimate (wrong)")
    if outside.any():
        ax.scatter(shown[outside, 0], shown[outside, 1], s=30, color="tab:red", marker="D",
                   facecolors="none", clip_on=False, zorder=3,
                   label=f"estimate off the view ({int(outside.sum())}), on the border")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_aspect("equal")
    ax.set_title(f"{title}: top view")
    ax.legend(loc="best", fontsize=8)
    traj = out_dir / "trajectory.png"
    fig.tight_layout()
    fig.savefig(traj, dpi=120)
    plt.close(fig)

    t = np.array([r.t_s for r in records])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    rre = np.array([r.rre_deg for r in records])
    rte = np.array([r.rte_m for r in records])
    a1.plot(t, rre, ".-", color="tab:blue")
    a1.set_ylabel("RRE (deg)")
    a2.plot(t, rte, ".-", color="tab:orange")
    a2.set_ylabel("RTE (m)")
    a2.set_xlabel("bag time (s)")
    for ax_ in (a1, a2):
        for r in records:
            if r.status not in POSED:
                ax_.axvline(r.t_s, color="tab:red" if r.status == "failed" else "0.7",
                            lw=0.8, alpha=0.6)
        ax_.set_ylim(bottom=0)
    a1.set_title(f"{title}: error over time (vertical lines: no pose; red = failed, "
                 "grey = dropped)", fontsize=9)
    errors = out_dir / "errors.png"
    fig.tight_layout()
    fig.savefig(errors, dpi=120)
    plt.close(fig)
    return traj, errors


def _fmt(v, spec):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def print_summary(s: dict) -> None:
    """Three lines of the summary ``s`` on stdout."""
    print(f"[a2si-bag-eval] {s['mode']}: {s['frames']} frames, {s['registered']} with a pose "
          f"({_fmt(100 * s['pose_fraction'], '.1f')} %), {s['successful']} within "
          f"{100 * s['RR_threshold_m']:.0f} cm")
    print(f"  RR {_fmt(100 * s['RR'], '.1f')} %   RRE mean/median {_fmt(s['RRE_mean'], '.2f')} / "
          f"{_fmt(s['RRE_median'], '.2f')} deg   RTE mean/median {_fmt(s['RTE_mean'], '.3f')} / "
          f"{_fmt(s['RTE_median'], '.3f')} m")
    print(f"  latency median {_fmt(s['latency_ms_median'], '.0f')} ms (p90 "
          f"{_fmt(s['latency_ms_p90'], '.0f')} ms)   failed {s['failed']}   dropped "
          f"{s['dropped']}   answered within {ANSWER_MS:.0f} ms "
          f"{_fmt(100 * s[f'answered_within_{ANSWER_MS:.0f}ms'], '.0f')} %")
    if s.get("late"):
        print(f"  late poses {s['late']} (answered as dropped, posed when the flow caught up "
              f"through them; median {_fmt(s['late_pose_ms_median'], '.0f')} ms after the image)")
    if s.get("initial_pose", "none") != "none":
        print(f"  initial pose: {s['initial_pose']} (the node did not search the map for it)")
