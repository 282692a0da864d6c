"""The pictures and plots of ``a2si-eval`` (a2si_core.train.evaluate): a pair's
correspondences, the per-pair RMSE and the generalisation buckets, drawn with matplotlib
(Agg backend, imported only when a picture is drawn)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from a2si_core.geometry import project, transform_points
from a2si_core.metrics import IR_THRESHOLD, RR_THRESHOLD, correspondence_errors

MAX_LINES = 150             # correspondences drawn per picture


def save_correspondence_picture(path: Path, sample, pixels: np.ndarray, points: np.ndarray,
                                record: dict, threshold: float = IR_THRESHOLD) -> None:
    """Image (left) and the cloud rendered from the GT camera (right), matches as lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = sample.image
    h, w = img.shape[:2]
    cam = transform_points(sample.T_cam_from_cloud, sample.points.astype(np.float64))
    uv, z = project(sample.K, cam)
    vis = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    fig, ax = plt.subplots(figsize=(12, 4.8), dpi=90)
    ax.imshow(img, extent=(0, w, h, 0))
    ax.set_facecolor("black")
    ax.add_patch(plt.Rectangle((w, 0), w, h, color="black"))
    ax.scatter(uv[vis, 0] + w, uv[vis, 1], c=z[vis], s=1.0, cmap="viridis", linewidths=0)
    if len(pixels):
        err = correspondence_errors(pixels, points, sample.depth, sample.K, sample.T_cam_from_cloud)
        puv, pz = project(sample.K, transform_points(sample.T_cam_from_cloud,
                                                     np.asarray(points, np.float64)))
        ok = np.isfinite(puv).all(axis=1) & (pz > 0)
        sel = np.flatnonzero(ok)
        if len(sel) > MAX_LINES:
            sel = sel[np.linspace(0, len(sel) - 1, MAX_LINES).round().astype(int)]
        for k in sel:
            good = np.isfinite(err[k]) and err[k] < threshold
            ax.plot([pixels[k, 0], puv[k, 0] + w], [pixels[k, 1], puv[k, 1]], lw=0.6,
                    color="lime" if good else "red", alpha=0.8)
    ax.set_xlim(0, 2 * w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    rmse = record["RMSE"]
    ax.set_title(f"{record['scene']} {record['name']}: IR {100 * record['IR']:.1f}%, "
                 f"{record['num_corr']} matches, RMSE "
                 f"{'-' if not math.isfinite(rmse) else f'{100 * rmse:.1f} cm'}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_rmse_plot(path: Path, records: list[dict], threshold: float = RR_THRESHOLD) -> None:
    """Per-pair RMSE (log scale), unregistered pairs drawn at the top in grey."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rmse = np.array([r["RMSE"] for r in records], dtype=np.float64)
    finite = np.isfinite(rmse)
    top = max(float(rmse[finite].max()) * 2 if finite.any() else 1.0, 10 * threshold)
    fig, ax = plt.subplots(figsize=(10, 4), dpi=90)
    x = np.arange(len(rmse))
    ok = finite & (rmse < threshold)
    bad = finite & ~ok
    ax.scatter(x[ok], rmse[ok], s=12, color="tab:green", label=f"RMSE < {100 * threshold:.0f} cm")
    ax.scatter(x[bad], rmse[bad], s=12, color="tab:red", label="registered, too far")
    ax.scatter(x[~finite], np.full((~finite).sum(), top), s=12, marker="x", color="grey",
               label="not registered")
    ax.axhline(threshold, color="black", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("pair")
    ax.set_ylabel("RMSE (m)")
    ax.set_title(f"per-pair RMSE: RR {100 * ok.mean():.1f}% of {len(rmse)} pairs")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_generalisation_plot(path: Path, report: dict) -> None:
    """``bucket_report`` output as bars: the view-distance histogram (images), RR and IR per
    distance bucket (when measured) and per image-fragment gap bucket."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("histogram", "distance", "gap") if k in report]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.8), dpi=90,
                             squeeze=False)
    for ax, key in zip(axes[0], panels):
        if key == "histogram":
            hist = report["histogram"]
            x = np.arange(len(hist["buckets"]))
            ax.bar(x, hist["views"], color="tab:blue")
            ax.set_xticks(x, hist["buckets"], fontsize=8)
            ax.set_xlabel("view distance (m)")
            ax.set_ylabel("images")
            ax.set_title("distance to the nearest training view", fontsize=9)
            continue
        rows = report[key]
        x = np.arange(len(rows))
        rr = [100 * r["RR"] if math.isfinite(r["RR"]) else 0.0 for r in rows]
        ir = [100 * r["IR"] if math.isfinite(r["IR"]) else 0.0 for r in rows]
        ax.bar(x - 0.2, rr, 0.4, color="tab:green", label="RR")
        ax.bar(x + 0.2, ir, 0.4, color="tab:orange", label="IR")
        for xi, r in zip(x, rows):
            ax.text(xi, 102, f"{r['pairs']}", ha="center", fontsize=7)
        ax.set_xticks(x, [r["bucket"] for r in rows], fontsize=8)
        ax.set_ylim(0, 125)
        ax.set_ylabel("%")
        ax.set_xlabel("view distance (m)" if key == "distance" else "image-fragment gap (frames)")
        ax.set_title(f"RR / IR per {'view distance' if key == 'distance' else 'gap'} "
                     "(numbers: pairs)", fontsize=9)
        ax.legend(fontsize=8, loc="upper center", ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
