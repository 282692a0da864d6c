"""Registration metrics of the paper / 2D3D-MATR: IR, FMR, RR, PIR, RRE, RTE.

Per pair (``evaluate_pair``), then per scene (mean over its pairs), then the mean over scenes
(``aggregate``). Definitions (thresholds are keyword arguments with the paper's defaults):

- IR  (inlier ratio): fraction of predicted pixel-point matches whose 3-D distance is below
  5 cm, the pixel being back-projected with its ground-truth depth and the point moved into the
  camera by the GT pose. Matches whose pixel has no valid GT depth cannot be judged and are left
  out of the ratio (``num_judged`` says how many were judged); no judged match gives IR 0.
- FMR (feature matching recall): fraction of pairs with IR >= 10 %.
- RR  (registration recall): fraction of pairs with RMSE < 10 cm, where
  RMSE = sqrt(mean_i ||T_gt p_i - T_est p_i||^2) over the points of the input cloud; a pair
  without an estimate (not registered) counts as a failure with RMSE = inf.
- PIR (patch inlier ratio): fraction of predicted image-patch/point-patch pairs whose GT patch
  overlap (``a2si_core.data.supervision.patch_overlaps``) is > 0.
- RRE (degrees, geodesic) and RTE (metres) of the estimate, averaged over the pairs that are
  registered successfully (RMSE < 10 cm), as the baseline reports them.
- ORR (oracle registration recall, not in the paper): RR of a pose fitted to the pair's correct
  matches only (those counted by IR; EPnP, then Levenberg-Marquardt). It says what a perfect
  outlier rejection would reach with these matches: ORR low, the matches are not good enough;
  ORR high and RR low, the correct ones are there but not isolated. A diagnostic (uses the GT).

Records and results hold fractions (0..1), degrees and metres; ``format_table1`` prints them
in percent in the layout of the paper's Table 1.
"""
from __future__ import annotations

import math
from collections import defaultdict

import cv2
import numpy as np

from a2si_core.geometry import (is_rigid, make_transform, rotation_error_deg,
                                transform_points, translation_error)

IR_THRESHOLD = 0.05          # metres
FMR_THRESHOLD = 0.10         # inlier ratio
RR_THRESHOLD = 0.10          # metres RMSE
ORACLE_MIN_MATCHES = 6       # EPnP's minimum; fewer correct matches -> no oracle pose
METRIC_KEYS = ("IR", "FMR", "RR", "PIR", "RRE", "RTE")


def _check_transform(T, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    return T


def correspondence_errors(pixels: np.ndarray, points: np.ndarray, depth: np.ndarray, K: np.ndarray,
                          T_cam_from_cloud_gt: np.ndarray) -> np.ndarray:
    """3-D error (metres) of each pixel-point match under the GT pose; NaN where depth is invalid.

    pixels (M,2) float (u,v) in the depth image's coordinates; points (M,3) cloud frame;
    depth HxW metres (0 invalid); K (3,3). The pixel is back-projected at its own (sub-pixel)
    position with the depth of the nearest pixel.
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pixels) != len(points):
        raise ValueError(f"pixels ({len(pixels)}) and points ({len(points)}) differ in length")
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be HxW, got shape {depth.shape}")
    T = _check_transform(T_cam_from_cloud_gt, "T_cam_from_cloud_gt")
    h, w = depth.shape
    ui = np.round(pixels[:, 0]).astype(np.int64)
    vi = np.round(pixels[:, 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & np.all(np.isfinite(pixels), axis=1)
    z = np.zeros(len(pixels))
    z[inside] = depth[vi[inside], ui[inside]]
    valid = inside & np.isfinite(z) & (z > 0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pix_3d = np.stack([(pixels[:, 0] - cx) * z / fx, (pixels[:, 1] - cy) * z / fy, z], axis=1)
    errors = np.linalg.norm(pix_3d - transform_points(T, points), axis=1)
    errors[~valid] = np.nan
    return errors


def inlier_ratio(pixels, points, depth, K, T_cam_from_cloud_gt, threshold: float = IR_THRESHOLD
                 ) -> tuple[float, int]:
    """(IR, number of judged matches): share of valid-depth matches with error < threshold."""
    return _share_below(correspondence_errors(pixels, points, depth, K, T_cam_from_cloud_gt),
                        threshold)


def _share_below(errors: np.ndarray, threshold: float) -> tuple[float, int]:
    judged = np.isfinite(errors)
    n = int(judged.sum())
    return (float((errors[judged] < threshold).sum()) / n if n else 0.0), n


def oracle_pose(pixels: np.ndarray, points: np.ndarray, errors: np.ndarray, K: np.ndarray,
                threshold: float = IR_THRESHOLD) -> np.ndarray | None:
    """(4,4) T_cam_from_cloud fitted to the matches whose GT error is below ``threshold``
    (EPnP, then Levenberg-Marquardt on their reprojection error); None with fewer than
    ``ORACLE_MIN_MATCHES`` such matches, or when the fit is not a finite rigid pose (EPnP on
    near-degenerate matches can return NaN): no oracle pose for that pair, not an error."""
    good = np.isfinite(errors) & (errors < threshold)
    if good.sum() < ORACLE_MIN_MATCHES:
        return None
    obj = np.ascontiguousarray(points[good], dtype=np.float64)
    img = np.ascontiguousarray(pixels[good], dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_EPNP)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    except cv2.error:        # degenerate (e.g. collinear) correct matches
        return None
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    T = make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    return T if np.all(np.isfinite(T)) and is_rigid(T) else None


def registration_rmse(points: np.ndarray, T_est, T_gt) -> float:
    """sqrt(mean ||T_gt p - T_est p||^2) over the cloud's points (metres); inf without T_est."""
    if T_est is None:
        return math.inf
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise ValueError("registration_rmse needs a non-empty cloud")
    diff = transform_points(_check_transform(T_gt, "T_gt"), points) - transform_points(
        _check_transform(T_est, "T_est"), points)
    return float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1))))


def patch_inlier_ratio(patch_pairs: np.ndarray, patch_overlap: np.ndarray) -> float:
    """Fraction of predicted (image patch, point patch) index pairs with GT overlap > 0.

    patch_pairs (P,2) int; patch_overlap (num_img_patches, num_pcd_patches). No pair gives 0.
    """
    patch_pairs = np.asarray(patch_pairs, dtype=np.int64).reshape(-1, 2)
    patch_overlap = np.asarray(patch_overlap)
    if len(patch_pairs) == 0:
        return 0.0
    if (patch_pairs.min() < 0 or patch_pairs[:, 0].max() >= patch_overlap.shape[0]
            or patch_pairs[:, 1].max() >= patch_overlap.shape[1]):
        raise ValueError(f"patch_pairs index outside the overlap matrix {patch_overlap.shape}")
    return float(np.mean(patch_overlap[patch_pairs[:, 0], patch_pairs[:, 1]] > 0))


def evaluate_pair(scene: str, name: str, T_gt, points, *, T_est=None, pixels=None,
                  corr_points=None, depth=None, K=None, patch_pairs=None, patch_overlap=None,
                  ir_threshold: float = IR_THRESHOLD, fmr_threshold: float = FMR_THRESHOLD,
                  rr_threshold: float = RR_THRESHOLD) -> dict:
    """One pair's record.

    T_gt / T_est: (4,4) T_cam_from_cloud (T_est None = not registered); points (N,3) the input
    cloud; pixels (M,2) / corr_points (M,3) the predicted matches (need depth HxW and K for IR);
    patch_pairs (P,2) with patch_overlap (Pi,Pp) for PIR. Metrics whose inputs are absent are NaN.

    Returns {scene, name, IR, FMR, RR, ORR, PIR, RRE, RTE, RMSE, oracle_RMSE, num_corr,
    num_judged, registered, median_depth}; FMR, RR and ORR are 0/1 per pair, RRE/RTE are NaN
    without an estimate, ORR/oracle_RMSE NaN without predicted matches.
    """
    T_gt = _check_transform(T_gt, "T_gt")
    rec = {"scene": str(scene), "name": str(name)}
    if pixels is not None:
        if corr_points is None:
            raise ValueError("predicted pixels need their corr_points (M,3)")
        if depth is None or K is None:
            raise ValueError("IR needs the GT depth and K with the predicted pixels")
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        corr_points = np.asarray(corr_points, dtype=np.float64).reshape(-1, 3)
        errors = correspondence_errors(pixels, corr_points, depth, K, T_gt)
        ir, n = _share_below(errors, ir_threshold)
        oracle_rmse = registration_rmse(points, oracle_pose(pixels, corr_points, errors, K,
                                                            ir_threshold), T_gt)
        rec.update(IR=ir, FMR=float(ir >= fmr_threshold), num_corr=int(len(pixels)),
                   num_judged=n, oracle_RMSE=oracle_rmse, ORR=float(oracle_rmse < rr_threshold))
    else:
        rec.update(IR=math.nan, FMR=math.nan, num_corr=0, num_judged=0, oracle_RMSE=math.nan,
                   ORR=math.nan)
    rmse = registration_rmse(points, T_est, T_gt)
    rec.update(RMSE=rmse, RR=float(rmse < rr_threshold), registered=T_est is not None)
    if T_est is not None:
        T_est = _check_transform(T_est, "T_est")
        rec.update(RRE=rotation_error_deg(T_gt[:3, :3], T_est[:3, :3]),
                   RTE=translation_error(T_gt[:3, 3], T_est[:3, 3]))
    else:
        rec.update(RRE=math.nan, RTE=math.nan)
    rec["PIR"] = (patch_inlier_ratio(patch_pairs, patch_overlap)
                  if patch_pairs is not None and patch_overlap is not None else math.nan)
    if depth is not None:
        d = np.asarray(depth)
        d = d[np.isfinite(d) & (d > 0)]
        rec["median_depth"] = float(np.median(d)) if len(d) else math.nan
    else:
        rec["median_depth"] = math.nan
    return rec


def _mean(values) -> float:
    values = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(values)) if values else math.nan


def _summarise(records: list[dict], rr_threshold: float) -> dict:
    ok = [r for r in records if r["RMSE"] < rr_threshold]
    out = {k: _mean(r[k] for r in records) for k in ("IR", "FMR", "RR", "PIR")}
    out["ORR"] = _mean(r.get("ORR", math.nan) for r in records)
    out["RRE"] = _mean(r["RRE"] for r in ok)
    out["RTE"] = _mean(r["RTE"] for r in ok)
    out["median_depth"] = _mean(r.get("median_depth", math.nan) for r in records)
    out["num_pairs"] = len(records)
    return out


def aggregate(records: list[dict], rr_threshold: float = RR_THRESHOLD) -> dict:
    """Per-pair records -> {"mean": {...}, "scenes": {scene: {...}}, "pairs": records}.

    A scene's IR/FMR/RR/PIR are means over its pairs, RRE/RTE means over its successfully
    registered pairs; "mean" averages the scenes' values (scenes without a value are skipped).
    """
    if not records:
        raise ValueError("aggregate needs at least one pair record")
    by_scene: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        by_scene[r["scene"]].append(r)
    scenes = {s: _summarise(rs, rr_threshold) for s, rs in sorted(by_scene.items())}
    mean = {k: _mean(v[k] for v in scenes.values())
            for k in METRIC_KEYS + ("ORR", "median_depth")}
    mean["num_pairs"] = len(records)
    return {"mean": mean, "scenes": scenes, "pairs": list(records)}


_TABLE1_ORDER = {"chess": "Chess", "fire": "Fire", "heads": "Heads", "office": "Office",
                 "pumpkin": "Pumpkin", "redkitchen": "Kitchen", "stairs": "Stairs"}


def scene_label(scene: str) -> str:
    """Column label as in Table 1: 'redkitchen' -> 'Kitchen', 'scene_11' -> 'Scene-11'."""
    if scene in _TABLE1_ORDER:
        return _TABLE1_ORDER[scene]
    if scene.startswith("scene_"):
        return "Scene-" + scene[len("scene_"):]
    return scene


def _scene_order(scenes) -> list[str]:
    known = [s for s in _TABLE1_ORDER if s in scenes]
    return known + sorted(s for s in scenes if s not in _TABLE1_ORDER)


def format_table1(results: dict, model: str = "A2SI") -> str:
    """The paper's Table 1 layout for one dataset: Mdpt(m), then IR / FMR / RR blocks (percent),
    scenes as columns (paper order) plus Mean. Also appends PIR / ORR / RRE / RTE rows."""
    scenes = _scene_order(results["scenes"])
    cols = [scene_label(s) for s in scenes] + ["Mean"]
    width = max(8, max(len(c) for c in cols) + 1)
    name_w = max(len(model), len("Mdpt(m)"), len("RRE(deg)")) + 2

    def row(label, values, fmt):
        cells = ["-".rjust(width) if v is None or math.isnan(v) else fmt(v).rjust(width)
                 for v in values]
        return label.ljust(name_w) + "".join(cells)

    def values(key):
        return [results["scenes"][s][key] for s in scenes] + [results["mean"][key]]

    rule = "-" * (name_w + width * len(cols))
    lines = ["Model".ljust(name_w) + "".join(c.rjust(width) for c in cols), rule,
             row("Mdpt(m)", values("median_depth"), lambda v: f"{v:.2f}")]
    for key, title in (("IR", "Inlier Ratio"), ("FMR", "Feature Matching Recall"),
                       ("RR", "Registration Recall")):
        lines += [rule, f"{title} (%)".center(len(rule)), rule,
                  row(model, values(key), lambda v: f"{100 * v:.1f}")]
    lines += [rule, row("PIR(%)", values("PIR"), lambda v: f"{100 * v:.1f}"),
              row("ORR(%)", values("ORR"), lambda v: f"{100 * v:.1f}"),
              row("RRE(deg)", values("RRE"), lambda v: f"{v:.2f}"),
              row("RTE(m)", values("RTE"), lambda v: f"{v:.3f}"),
              row("pairs", [results["scenes"][s]["num_pairs"] for s in scenes]
                  + [results["mean"]["num_pairs"]], lambda v: f"{int(v)}")]
    return "\n".join(lines)


def print_table1(results: dict, model: str = "A2SI") -> None:
    """Print ``format_table1(results, model)``."""
    print(format_table1(results, model))


def json_safe(value):
    """Metrics for strict JSON: NaN / inf (no value) -> null, numpy scalars -> Python,
    tuples -> lists, recursively through dicts and lists."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
