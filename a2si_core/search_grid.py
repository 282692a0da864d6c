"""Crop centres of the coarse global search over the map's occupied cells only, ROS-free.

``localization.grid_crops`` (as of commit 6542ce2) lays a dense grid of crop centres over the
map's bounding box and counts every centre's points with a KD-tree: one stray point 400 m away
turns a kitchen into a 201 x 201 x 201 grid (8 M centres: 25-70 s and ~850 MB on this 2-core
machine) although almost every centre is empty.
``occupied_grid_crops`` takes the same inputs and returns the same crops (the same centres:
``lo + stride * k``, the same cubes of side ``crop_size``, the same ``min_points`` filter, the
same order, most populated first, ties in grid order), but only ever visits centres whose
cube holds a point:

1. every point gets, per axis, the range of centre indices ``k`` whose cube holds it,
   ``ceil((p - lo - h) / stride) <= k <= floor((p - lo + h) / stride)`` with
   ``h = crop_size / 2`` (clipped to the grid). Points sharing their three ranges form one
   group: a group is a piece of an occupied grid cell (at most 27 per cell), so there are
   ``G <= 27 x occupied cells`` groups, whatever the map's extent;
2. each group adds its size to the ``<= L^3`` centres its ranges span
   (``L = floor(crop_size / stride) + 1``); summed per centre this is the exact point count
   of every non-empty crop;
3. the ``max_crops`` most populated centres with at least ``min_points`` get their points:
   the concatenated groups whose ranges hold them.

Cost: one sort of the N points' group keys (O(N log N)) plus the expansion of step 2, which
is at most ``max_pairs`` (centre, group) pairs (default 4 M, ~160 MB at most while counting);
a map that would need more (a very fine ``stride`` over a large occupied volume) raises a
ValueError naming the numbers instead of running for minutes. Memory beyond the output is
O(N) int64 for the sort plus O(max_pairs). Cube faces are compared in float64 as
``localization.grid_crops``'s KD-tree does; a point exactly on a face may fall on the other
side of it from there (measure zero for real maps).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np
from tqdm import tqdm

# (centre, group) pairs expanded at most; each costs ~40 bytes while counting (key, weight,
# np.unique's sorted copy and inverse).
MAX_PAIRS = 4_000_000
# groups expanded per step: bounds the temporary (chunk, L^3, 3) index array.
_CHUNK_PAIRS = 1_000_000
# points keyed per step: bounds the float64 temporaries of step 1.
_CHUNK_POINTS = 1_000_000
# above this many points the key pass shows progress.
_PROGRESS_POINTS = 4_000_000


def _group_keys(points: np.ndarray, lo: np.ndarray, stride: float, half: float,
                counts: np.ndarray, span: int) -> np.ndarray:
    """(N,3) points -> (N,) int64 key of each point's per-axis centre-index ranges, -1 for a
    point no cube holds (possible when crop_size < stride).

    Per axis the range is packed as ``k_lo * span + (k_hi - k_lo)`` with ``span = L``, then the
    three axes in mixed radix ``counts[d] * span`` (x most significant).
    """
    radix = counts.astype(np.int64) * span
    keys = np.empty(len(points), dtype=np.int64)
    chunks = range(0, len(points), _CHUNK_POINTS)
    for s in tqdm(chunks, desc="search grid: keying points", unit="chunk",
                  disable=len(points) < _PROGRESS_POINTS, leave=False):
        a = (points[s:s + _CHUNK_POINTS].astype(np.float64) - lo) / stride
        k_lo = np.maximum(np.ceil(a - half / stride), 0).astype(np.int64)
        k_hi = np.minimum(np.floor(a + half / stride), counts - 1).astype(np.int64)
        empty = (k_hi < k_lo).any(axis=1)
        v = k_lo * span + (k_hi - k_lo)
        key = (v[:, 0] * radix[1] + v[:, 1]) * radix[2] + v[:, 2]
        key[empty] = -1
        keys[s:s + _CHUNK_POINTS] = key
    return keys


def _decode_groups(keys: np.ndarray, counts: np.ndarray, span: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(G,) group keys -> (G,3) first centre index and (G,3) range length per axis."""
    radix = counts.astype(np.int64) * span
    v = np.empty((len(keys), 3), dtype=np.int64)
    rest = keys
    for d in (2, 1, 0):
        v[:, d] = rest % radix[d]
        rest = rest // radix[d]
    return v // span, v % span + 1


def _pairs(k_lo: np.ndarray, length: np.ndarray, span: int, counts: np.ndarray
           ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Every (centre key, group index) pair, in chunks: centre keys pack ``k`` as
    ``(kx * counts_y + ky) * counts_z + kz``, the grid order of ``grid_crops``."""
    offsets = np.stack(np.meshgrid(*[np.arange(span)] * 3, indexing="ij"), -1).reshape(-1, 3)
    step = max(1, _CHUNK_PAIRS // len(offsets))
    for s in range(0, len(k_lo), step):
        lo, ln = k_lo[s:s + step], length[s:s + step]
        valid = (offsets[None, :, :] < ln[:, None, :]).all(axis=2)          # (g, L^3)
        g, o = np.nonzero(valid)
        k = lo[g] + offsets[o]
        yield (k[:, 0] * counts[1] + k[:, 1]) * counts[2] + k[:, 2], g + s


def occupied_grid_crops(points: np.ndarray, crop_size: float, stride: float, min_points: int,
                        max_crops: int, max_pairs: int = MAX_PAIRS) -> list[np.ndarray]:
    """Overlapping cubic crops of the map for the global search; a drop-in replacement for
    ``localization.grid_crops`` whose cost does not depend on the map's extent.

    Args:
        points: (N,3) map points.
        crop_size: cube side in metres (about the extent one camera view covers).
        stride: pitch of the crop-centre grid in metres (< crop_size gives overlap).
        min_points: crops with fewer points are skipped (>= 1: empty crops never are
            candidates).
        max_crops: at most this many crops, the most populated first.
        max_pairs: bound on the (centre, occupied group) pairs counted (module docstring).
    Returns:
        list of (M_i,) sorted int64 index arrays into ``points``, most populated first.
    Raises:
        ValueError: bad shapes or sizes, or a map needing more than ``max_pairs`` pairs.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be a non-empty (N,3) array, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or Inf: remove them before the search grid")
    if crop_size <= 0 or stride <= 0:
        raise ValueError(f"crop_size and stride must be > 0, got {crop_size}, {stride}")
    if min_points < 1 or max_crops < 1:
        raise ValueError(f"min_points and max_crops must be >= 1, got {min_points}, {max_crops}")
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    steps = np.floor((hi - lo) / stride) + 1
    half = crop_size / 2
    span = int(np.floor(crop_size / stride)) + 1
    # tested in float64 with a factor-2 margin, before any int64 arithmetic can overflow
    if not float(np.prod(steps * span)) < 2.0 ** 62:
        raise ValueError(f"map extent {np.round(hi - lo, 1).tolist()} m at stride {stride} m "
                         f"gives a centre grid too large to index in int64")
    counts = steps.astype(np.int64)

    keys = _group_keys(points, lo, stride, half, counts, span)
    order = np.argsort(keys, kind="stable")     # stable: each group's indices come out sorted
    sorted_keys = keys[order]
    del keys
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    ends = np.r_[starts[1:], len(sorted_keys)]
    group_keys = sorted_keys[starts]
    del sorted_keys
    if group_keys[0] < 0:                       # points no cube holds
        starts, ends, group_keys = starts[1:], ends[1:], group_keys[1:]
    if len(group_keys) == 0:
        return []
    sizes = ends - starts
    k_lo, length = _decode_groups(group_keys, counts, span)
    num_pairs = int(np.prod(length, axis=1).sum())
    if num_pairs > max_pairs:
        raise ValueError(f"the search grid needs {num_pairs:,} (centre, occupied cell) pairs "
                         f"> max_pairs {max_pairs:,}: {len(group_keys):,} occupied groups x up "
                         f"to {span ** 3} centres each; raise stride ({stride} m) or max_pairs")

    centre_keys, weights = [], []
    for ck, g in _pairs(k_lo, length, span, counts):
        centre_keys.append(ck)
        weights.append(sizes[g])
    centres, inverse = np.unique(np.concatenate(centre_keys), return_inverse=True)
    crop_sizes = np.bincount(inverse, weights=np.concatenate(weights)).astype(np.int64)
    del centre_keys, weights, inverse
    # same ranking as grid_crops: stable on grid order, so equal sizes keep grid order
    ranked = np.argsort(-crop_sizes, kind="stable")
    chosen = ranked[crop_sizes[ranked] >= min_points][:max_crops]
    if len(chosen) == 0:
        return []
    chosen_keys = centres[chosen]

    sorter = np.argsort(chosen_keys)
    sorted_chosen = chosen_keys[sorter]
    slots, groups = [], []
    for ck, g in _pairs(k_lo, length, span, counts):
        pos = np.minimum(np.searchsorted(sorted_chosen, ck), len(sorted_chosen) - 1)
        hit = sorted_chosen[pos] == ck
        slots.append(sorter[pos[hit]])
        groups.append(g[hit])
    slots, groups = np.concatenate(slots), np.concatenate(groups)
    by_slot = np.argsort(slots, kind="stable")
    bounds = np.searchsorted(slots[by_slot], np.arange(len(chosen) + 1))
    crops = []
    for c in range(len(chosen)):
        member = groups[by_slot[bounds[c]:bounds[c + 1]]]
        crops.append(np.sort(np.concatenate([order[starts[j]:ends[j]] for j in member])))
    return crops
