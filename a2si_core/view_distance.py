"""Distance of evaluation views from the training views, and registration recall by distance.

A validation image seen from nearly where a training image was taken measures memory rather
than matching (issue 18: on redkitchen 450-599 every view lies within 0.37 m of a training
view looking the same way; on later, unshared frames the median is 0.46 m and RR drops to a
third). This module says how far each evaluated view is from training:

- *training cameras*: the camera-to-world poses of every frame of a training selection (a raw
  root and frame ranges, as ``a2si-train --data ROOT --frames 0:275,475:600`` selects them),
  read with the project's readers, per (scene, sequence). A training camera counts only for
  images of its own scene: the sequences of a 7-Scenes scene (and of an ``a2si-synth`` room)
  share the scene's world frame, an RGB-D v2 scene is one sequence, another scene is another
  room. The scene name identifies the room: two roots with the same scene names count as one;
- *view distance* of an evaluated camera: the distance (m) between its centre and the centre
  of the nearest training camera whose optical axis (+z of the camera, in the world) is within
  ``max_angle_deg`` (20) of its own; inf when there is none (another room, or no training
  camera looks that way): the 'no training view' bucket;
- *image-fragment gap*: |image frame index - the fragment's centre frame index| in frames,
  the fragment's centre being (start + end) / 2 (its anchor frame when it has an odd number
  of frames, as the paper's 25 do).

Buckets: distances ``[0, e0)``, ``[e0, e1)``, ..., ``[e_last, inf)`` (lower edge inclusive)
and 'no training view' (inf); gaps ``[0, g0]``, ``(g0, g1]``, ..., ``(g_last, inf)`` (upper
edge inclusive, labelled '<=25', '26-75', '76-150', '>150' for integer frames).
``bucket_report`` gives, per bucket, the pair count, RR (share of pairs with RMSE < 10 cm,
pooled over the bucket's pairs, not averaged per scene as Table 1) and the mean IR, plus the
histogram of view distances (each evaluated image counted once).

Pure numpy (and the readers); no torch, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Hashable, Iterable, Sequence

import numpy as np

from a2si_core.data.readers import open_reader

DEFAULT_MAX_ANGLE_DEG = 20.0
DISTANCE_EDGES = (0.2, 0.4, 0.6)        # metres
GAP_EDGES = (25, 75, 150)               # frames
NO_TRAINING_VIEW = "no training view"

SequenceKey = tuple[str, str]           # (scene, sequence)


@dataclass
class Cameras:
    """Camera-to-world poses of frames, per (scene, sequence).

    ``indices[key]``: (N,) int64 frame indices, ascending; ``poses[key]``: (N,4,4) float64
    ``T_world_from_cam`` of the colour camera (the one the images are taken with), row i
    belonging to ``indices[key][i]``; the sequences of one scene share its world frame.
    """
    indices: dict[SequenceKey, np.ndarray] = field(default_factory=dict)
    poses: dict[SequenceKey, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return sum(len(v) for v in self.indices.values())

    def union(self, other: "Cameras") -> "Cameras":
        """Both sets' cameras (a frame in both counts once)."""
        out = Cameras(dict(self.indices), dict(self.poses))
        for key, idx in other.indices.items():
            if key not in out.indices:
                out.indices[key], out.poses[key] = idx, other.poses[key]
                continue
            idx_all = np.concatenate([out.indices[key], idx])
            T_all = np.concatenate([out.poses[key], other.poses[key]])
            idx_all, first = np.unique(idx_all, return_index=True)
            out.indices[key], out.poses[key] = idx_all, T_all[first]
        return out

    def pose(self, scene: str, seq: str, index: int) -> np.ndarray:
        """(4,4) ``T_world_from_cam`` of one frame; KeyError naming it when absent."""
        key = (scene, seq)
        found = np.flatnonzero(self.indices.get(key, np.zeros(0, np.int64)) == index)
        if not len(found):
            raise KeyError(f"no camera pose for frame {index} of {scene}/{seq}")
        return self.poses[key][found[0]]

    def view_distance(self, scene: str, T_world_from_cam: np.ndarray,
                      max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> float:
        """``view_distance`` against this set's cameras of ``scene`` (all its sequences);
        inf for a scene without cameras here."""
        poses = [T for (sc, _), T in self.poses.items() if sc == scene]
        if not poses:
            return math.inf
        return view_distance(T_world_from_cam, np.concatenate(poses), max_angle_deg)


def read_cameras(dataset: str, root: str | Path, frames: Sequence[range] | None = None,
                 split: str = "all", scenes: Iterable[str] | None = None) -> Cameras:
    """Camera poses of every frame of a raw root's selection.

    dataset: '7scenes' or 'rgbdv2' (a raw layout, see ``a2si_core.data.readers``); frames:
    frame-index ranges whose union is kept (``a2si_core.data.sources.parse_frames`` output;
    None = all); split, scenes: as ``open_reader``. A selection with no frame is an error (a
    wrong root or range would otherwise read as 'no training view' everywhere).
    """
    selection = None if frames is None else {i for r in frames for i in r}
    reader = open_reader(dataset, root, split=split, scenes=scenes, frames=selection)
    cams = Cameras()
    for seq in reader.sequences():           # one per (scene, sequence)
        key = (seq.scene, seq.name)
        cams.indices[key] = np.array([f.index for f in seq.frames], dtype=np.int64)
        cams.poses[key] = np.stack([f.T_world_from_cam for f in seq.frames])
    if not len(cams):
        raise ValueError(f"no {dataset} frames under '{root}' for split '{split}'"
                         + ("" if frames is None else
                            " and frames " + ",".join(f"{r.start}:{r.stop}" for r in frames)))
    return cams


def view_distance(T_world_from_cam: np.ndarray, train_poses: np.ndarray,
                  max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> float:
    """Distance (m) from a camera to the nearest training camera looking the same way.

    T_world_from_cam: (4,4) the evaluated camera; train_poses: (N,4,4) training
    ``T_world_from_cam`` in the same world frame. Only training cameras whose optical axis
    (third rotation column) is at most ``max_angle_deg`` from the evaluated one's count;
    returns inf when none does (or N = 0).
    """
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    train = np.asarray(train_poses, dtype=np.float64).reshape(-1, 4, 4)
    if not len(train):
        return math.inf
    axis = T[:3, 2] / np.linalg.norm(T[:3, 2])
    axes = train[:, :3, 2] / np.linalg.norm(train[:, :3, 2], axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(axes @ axis, -1.0, 1.0)))
    near = angle <= max_angle_deg + 1e-9      # a camera built at the limit stays in (rounding)
    if not near.any():
        return math.inf
    return float(np.linalg.norm(train[near, :3, 3] - T[:3, 3], axis=1).min())


def fragment_gap(image_index: int, fragment_frames: tuple[int, int]) -> float:
    """|image frame index - the fragment's centre frame index| (frames); fragment_frames is
    the fragment's (first, last) frame index, both inclusive."""
    start, end = fragment_frames
    return abs(image_index - (start + end) / 2.0)


def distance_labels(edges: Sequence[float] = DISTANCE_EDGES) -> list[str]:
    """Bucket names of ``distance_buckets``: '<0.2', '0.2-0.4', ..., '>=0.6', 'no training
    view'."""
    inner = [f"{a:g}-{b:g}" for a, b in zip(edges, edges[1:])]
    return [f"<{edges[0]:g}", *inner, f">={edges[-1]:g}", NO_TRAINING_VIEW]


def distance_buckets(distances: np.ndarray, edges: Sequence[float] = DISTANCE_EDGES
                     ) -> np.ndarray:
    """(M,) view distances (m, inf = no training view) -> (M,) int64 index into
    ``distance_labels(edges)``; a bucket holds its lower edge ([0.2, 0.4) is '0.2-0.4')."""
    d = np.asarray(distances, dtype=np.float64).reshape(-1)
    _check_edges(edges)
    if np.isnan(d).any() or (d < 0).any():
        raise ValueError("view distances must be >= 0 or inf (no training view)")
    out = np.searchsorted(np.asarray(edges, dtype=np.float64), d, side="right")
    out[np.isinf(d)] = len(edges) + 1
    return out.astype(np.int64)


def gap_labels(edges: Sequence[int] = GAP_EDGES) -> list[str]:
    """Bucket names of ``gap_buckets``: '<=25', '26-75', '76-150', '>150'."""
    inner = [f"{a + 1}-{b}" for a, b in zip(edges, edges[1:])]
    return [f"<={edges[0]}", *inner, f">{edges[-1]}"]


def gap_buckets(gaps: np.ndarray, edges: Sequence[int] = GAP_EDGES) -> np.ndarray:
    """(M,) image-fragment gaps (frames) -> (M,) int64 index into ``gap_labels(edges)``; a
    bucket holds its upper edge (25 is '<=25', 26 is '26-75')."""
    g = np.asarray(gaps, dtype=np.float64).reshape(-1)
    _check_edges(edges)
    if any(int(e) != e for e in edges):
        raise ValueError(f"gap edges are whole frames, got {list(edges)}")
    if not np.isfinite(g).all() or (g < 0).any():
        raise ValueError("image-fragment gaps must be finite and >= 0")
    return np.searchsorted(np.asarray(edges, dtype=np.float64), g, side="left").astype(np.int64)


def _check_edges(edges: Sequence[float]) -> None:
    e = np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or not len(e) or not np.isfinite(e).all() or (e <= 0).any() or (
            np.diff(e) <= 0).any():
        raise ValueError(f"bucket edges must be finite, > 0 and increasing, got {list(edges)}")


def _bucket_rows(labels: list[str], bucket: np.ndarray, success: np.ndarray,
                 inlier_ratio: np.ndarray) -> list[dict]:
    rows = []
    for k, label in enumerate(labels):
        sel = bucket == k
        ir = inlier_ratio[sel]
        ir = ir[np.isfinite(ir)]           # pairs without matches have no IR (metrics: NaN)
        rows.append({"bucket": label, "pairs": int(sel.sum()),
                     "RR": float(success[sel].mean()) if sel.any() else math.nan,
                     "IR": float(ir.mean()) if len(ir) else math.nan})
    return rows


def bucket_report(success: np.ndarray, inlier_ratio: np.ndarray, gap: np.ndarray | None = None,
                  distances: np.ndarray | None = None,
                  views: Sequence[Hashable] | None = None,
                  distance_edges: Sequence[float] = DISTANCE_EDGES,
                  gap_edges: Sequence[int] = GAP_EDGES) -> dict:
    """RR and mean IR per view-distance bucket and per image-fragment gap bucket.

    success: (M,) bool, pair registered within the RR threshold (metrics' per-pair RR);
    inlier_ratio: (M,) IR per pair (NaN = no matches, left out of the mean); gap: (M,) frames,
    or None (no gap table); distances: (M,) view distances in metres (inf = no training
    view), or None (no distance table, no histogram); views: (M,) an id of each pair's image
    (pairs of one image share its view distance), so the histogram counts each image once;
    None = every pair is its own image.

    Returns {"gap": rows, "distance": rows, "histogram": {"buckets": labels, "views": counts,
    "median_m": median finite view distance (NaN if none)}}, keys present only for the inputs
    given; rows are [{"bucket", "pairs", "RR", "IR"}] in bucket order, RR/IR NaN for an empty
    bucket.
    """
    success = np.asarray(success, dtype=bool).reshape(-1)
    inlier_ratio = np.asarray(inlier_ratio, dtype=np.float64).reshape(-1)
    if len(inlier_ratio) != len(success):
        raise ValueError(f"{len(success)} successes but {len(inlier_ratio)} inlier ratios")
    out: dict = {}
    if gap is not None:
        g = np.asarray(gap, dtype=np.float64).reshape(-1)
        if len(g) != len(success):
            raise ValueError(f"{len(success)} pairs but {len(g)} gaps")
        out["gap"] = _bucket_rows(gap_labels(gap_edges), gap_buckets(g, gap_edges), success,
                                  inlier_ratio)
    if distances is not None:
        d = np.asarray(distances, dtype=np.float64).reshape(-1)
        if len(d) != len(success):
            raise ValueError(f"{len(success)} pairs but {len(d)} view distances")
        labels = distance_labels(distance_edges)
        bucket = distance_buckets(d, distance_edges)
        out["distance"] = _bucket_rows(labels, bucket, success, inlier_ratio)
        ids = list(range(len(d))) if views is None else list(views)
        if len(ids) != len(d):
            raise ValueError(f"{len(d)} pairs but {len(ids)} view ids")
        first: dict[Hashable, int] = {}          # image -> its first pair
        for i, v in enumerate(ids):
            first.setdefault(v, i)
        one_pair = np.array(sorted(first.values()), dtype=np.int64)
        per_view = d[one_pair]
        finite = per_view[np.isfinite(per_view)]
        out["histogram"] = {
            "buckets": labels,
            "views": np.bincount(bucket[one_pair], minlength=len(labels)).tolist(),
            "median_m": float(np.median(finite)) if len(finite) else math.nan}
    return out


def _pct(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{100 * value:.1f}"


def format_report(report: dict, max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG) -> str:
    """``bucket_report`` output -> the text tables ``a2si-eval`` prints."""
    lines = []
    if "histogram" in report:
        hist = report["histogram"]
        total = sum(hist["views"])
        median = hist["median_m"]
        lines.append(f"View distance: nearest training camera looking within {max_angle_deg:g} "
                     f"deg ({total} images, median "
                     f"{'-' if not math.isfinite(median) else f'{median:.2f} m'})")
        lines.append(f"{'bucket (m)':<18}{'images':>7}{'pairs':>7}{'RR (%)':>8}{'IR (%)':>8}  "
                     "histogram")
        peak = max(hist["views"]) or 1
        for count, row in zip(hist["views"], report["distance"]):
            lines.append(f"{row['bucket']:<18}{count:>7}{row['pairs']:>7}{_pct(row['RR']):>8}"
                         f"{_pct(row['IR']):>8}  {'#' * round(30 * count / peak)}".rstrip())
    if "gap" in report:
        if lines:
            lines.append("")
        lines.append("Image-fragment gap: |image frame - fragment centre frame|")
        lines.append(f"{'bucket (frames)':<18}{'pairs':>7}{'RR (%)':>8}{'IR (%)':>8}")
        for row in report["gap"]:
            lines.append(f"{row['bucket']:<18}{row['pairs']:>7}{_pct(row['RR']):>8}"
                         f"{_pct(row['IR']):>8}")
    return "\n".join(lines)
