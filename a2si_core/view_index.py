"""The view search's index of a map: ALIKED keypoints of its renderings at candidate
viewpoints, the retrieval of the views that look like an image (its disk cache:
``view_index_cache``; its lifecycle in the node: ``map_view_search``). What it is for, and the
steps: ``view_search``.
"""
from __future__ import annotations

import hashlib
import itertools
import logging
import os
import tempfile
import threading
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from a2si_core.config import PnPConfig
from a2si_core.data.novel_views import (ColoredCloud, RenderConfig, render_view, scaled_intrinsics,
                                        scaled_size)
from a2si_core.geometry import invert_transform, lift_pixels
from a2si_core.localization import MapIndex
from a2si_core.map_alignment import map_spacing
from a2si_core.mapped_npz import mapped_npz
from a2si_core.model.matching import mutual_topk_mask
from a2si_core.pnp import solve_pnp
from a2si_core.view_matching import ViewMatcher, front_depth
from a2si_core.view_search import ViewSearchConfig, candidate_viewpoints
from a2si_core.view_vocabulary import Vocabulary

log = logging.getLogger(__name__)

# Bump when the index's contents change: cached indices of another version are rebuilt.
_INDEX_VERSION = 2
# A view renders the map's points up to this many depth_max away (what lies behind its
# surfaces, for the z-buffer), with this frustum margin; it is kept when its rendering covers
# at least this share of the image (less is a view past the map's edge).
_RENDER_DEPTH_FACTOR = 2.0
_RENDER_MARGIN = 0.1
_MIN_COVERAGE = 0.3
# Views scored per matrix product in the retrieval: (16 x 256, 128) @ (128, 1024) keeps the
# similarity block (16 MB) near the cache; 1,000 views score in 1.3-1.5 s on two threads
# here, 1.5-1.7 s in blocks of 64.
_CHUNK_VIEWS = 16
# A build in progress offers a partial index (``build``'s ``snapshot``) once this many views
# are kept, and again each time they have grown by this factor: ~10 snapshots for a kitchen's
# 1,000 views, each searched once by the node (a search beside the build slows it).
_SNAPSHOT_FIRST = 32
_SNAPSHOT_GROWTH = 1.5
# How often a paused worker looks whether it may go on (s).
_PAUSE_POLL_S = 0.1


@dataclass
class Hypothesis:
    """A pose from the retrieval: ``T_cam_from_map``, its PnP inliers, which view gave it
    and that view's retrieval score."""
    T_cam_from_map: np.ndarray
    num_inliers: int
    view: int
    score: int


class ViewIndex:
    """ALIKED keypoints of the map rendered at candidate viewpoints (``view_search``).

    Arrays (V views, L = max_keypoints):
        T_map_from_view (V, 4, 4); descriptors (V, L, 128) float16, zero-padded;
        points (V, L, 3) float32 map points of the keypoints; counts (V,) int64 valid rows.
    ``vocabulary``: the visual words of these descriptors (``view_vocabulary``), learnt here
    when not given. ``partial``: the first views of a build in progress (``build``'s
    ``snapshot``), searched without a vocabulary.
    """

    def __init__(self, key: str, T_map_from_view: np.ndarray, descriptors: np.ndarray,
                 points: np.ndarray, counts: np.ndarray, cfg: ViewSearchConfig,
                 vocabulary: Vocabulary | None = None, partial: bool = False):
        self.key, self.cfg = key, cfg
        self.T_map_from_view = T_map_from_view
        self.descriptors = descriptors
        self.points = points
        self.counts = counts
        # a partial index (the first views of a build in progress) has no vocabulary: its
        # retrieval scores every view it has
        self.partial = partial
        self.vocabulary = (None if partial else
                           Vocabulary.build(descriptors, counts, cfg.vocabulary_words)
                           if vocabulary is None else vocabulary)

    @property
    def num_views(self) -> int:
        """Views kept (renderings that covered enough of the image)."""
        return len(self.counts)

    # Settings that only the retrieval reads: an index built under other values serves.
    _RETRIEVAL_ONLY = ("prefilter_views", "retrieval_keypoints", "min_similarity", "top_views",
                       "reprojection_px", "iterations", "min_inliers")

    @staticmethod
    def cache_key(map_key: str, K: np.ndarray, image_size: tuple[int, int],
                  cfg: ViewSearchConfig) -> str:
        """What an index depends on: the map's content hash, the camera and the settings that
        build it."""
        built_by = sorted((name, value) for name, value in asdict(cfg).items()
                          if name not in ViewIndex._RETRIEVAL_ONLY)
        h = hashlib.blake2b(digest_size=16)
        h.update(f"{_INDEX_VERSION}|{map_key}|{np.round(np.asarray(K, np.float64), 4).tolist()}"
                 f"|{tuple(image_size)}|{built_by}".encode())
        return h.hexdigest()

    @classmethod
    def build(cls, points: np.ndarray, colors: np.ndarray, K: np.ndarray,
              image_size: tuple[int, int], matcher: ViewMatcher, cfg: ViewSearchConfig,
              key: str, map_index: MapIndex | None = None, spacing: float | None = None,
              progress: Callable[[int, int], None] | None = None,
              show_progress: bool = False, workers: int = 1,
              cancelled: Callable[[], bool] | None = None,
              snapshot: Callable[["ViewIndex"], None] | None = None,
              pause: Callable[[], bool] | None = None) -> "ViewIndex":
        """Render the map at every candidate viewpoint and keep its keypoints.

        Args:
            points: (N, 3) map; colors: (N, 3) uint8 RGB per point.
            K, image_size: the camera image's intrinsics and (H, W).
            matcher: the ViewMatcher whose ALIKED extracts the keypoints.
            key: ``cache_key`` of this index.
            map_index: the map's MapIndex (each rendering draws only its frustum's points).
            spacing: the map's point spacing (m); None = measured.
            progress: called as ``progress(done, total)`` after each view.
            workers: threads rendering and extracting views side by side (the same index
                whatever their number).
            cancelled: polled between views and the vocabulary's steps; True stops the build
                (``Cancelled``).
            snapshot: called with a partial index of the views kept so far each time they
                have grown by ``_SNAPSHOT_GROWTH`` (from ``_SNAPSHOT_FIRST``), so that a search
                can start before the build ends (the viewpoints come in coverage order).
            pause: polled by the workers beyond the first before each view; while True they
                wait (the node tracks, and a core is its).
        Raises:
            Cancelled: ``cancelled()`` turned True.
        """
        points = np.asarray(points, np.float32)
        colors = np.asarray(colors, np.uint8)
        map_index = map_index or MapIndex(points)
        spacing = map_spacing(points) if spacing is None else float(spacing)
        viewpoints = candidate_viewpoints(points, K, image_size, cfg)
        K_small = scaled_intrinsics(K, cfg.scale)
        size = scaled_size(image_size, cfg.scale)
        L = cfg.max_keypoints

        def one_view(T: np.ndarray):
            """(descriptors (L, 128) float16, points (L, 3), count) of the rendering at T, or
            None when it covers too little of the image."""
            idx = map_index.crop(invert_transform(T), K_small, size, 0.1,
                                 _RENDER_DEPTH_FACTOR * cfg.depth_max, _RENDER_MARGIN)
            if len(idx) < 4:
                return None
            cloud = ColoredCloud(points[idx], colors[idx], np.ones(len(idx), np.int64), spacing)
            view = render_view(cloud, T, K_small, size, RenderConfig())
            if view.coverage < _MIN_COVERAGE:
                return None
            keypoints, descriptors, _ = matcher.keypoints().extract(view.image, L)
            depth = front_depth(view.depth, keypoints.astype(np.float64),
                                matcher.cfg.max_depth_spread)
            has = depth > 0
            n = int(has.sum())
            d = np.zeros((L, descriptors.shape[1]), np.float16)
            p = np.zeros((L, 3), np.float32)
            d[:n] = descriptors[has]
            p[:n] = lift_pixels(keypoints[has], depth[has], K_small, T)
            return d, p, n

        def check() -> None:
            if cancelled is not None and cancelled():
                raise Cancelled("the map was replaced")
        # rows are written in place, in order: a snapshot is views of the first rows, no copy
        V = len(viewpoints)
        all_T = np.zeros((V, 4, 4))
        all_d = np.zeros((V, L, 128), np.float16)
        all_p = np.zeros((V, L, 3), np.float32)
        all_n = np.zeros(V, np.int64)
        kept = 0
        next_snapshot = _SNAPSHOT_FIRST
        stop = cancelled if cancelled is not None else (lambda: False)
        results = _in_order(one_view, viewpoints, workers, stop=stop,
                            pause=pause if pause is not None else (lambda: False))
        try:
            for i, (T, got) in enumerate(tqdm(zip(viewpoints, results), total=V,
                                              desc="view search: indexing the map",
                                              unit="view", disable=not show_progress,
                                              leave=False)):
                check()
                if got is not None:
                    all_T[kept], all_d[kept], all_p[kept], all_n[kept] = T, got[0], got[1], got[2]
                    kept += 1
                if snapshot is not None and kept >= next_snapshot and i + 1 < V:
                    snapshot(cls(key, all_T[:kept], all_d[:kept], all_p[:kept], all_n[:kept],
                                 cfg, partial=True))
                    next_snapshot = max(kept + 1, int(np.ceil(kept * _SNAPSHOT_GROWTH)))
                if progress is not None:
                    progress(i + 1, V)
        finally:
            results.close()                        # the workers stop and are joined
        check()
        if kept == 0:
            return cls(key, np.zeros((0, 4, 4)), np.zeros((0, L, 128), np.float16),
                       np.zeros((0, L, 3), np.float32), np.zeros(0, np.int64), cfg)
        descriptors, counts = all_d[:kept], all_n[:kept]
        # the vocabulary (~15 s for a kitchen) stops as the views do when the map is replaced
        vocabulary = Vocabulary.build(descriptors, counts, cfg.vocabulary_words, check=check)
        return cls(key, all_T[:kept], descriptors, all_p[:kept], counts, cfg, vocabulary)

    def save(self, path: str | Path) -> None:
        """Write the index to ``path`` (.npz) atomically: a temporary file beside it, renamed."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp.npz", dir=path.parent)
        os.close(fd)
        try:
            vocab = self.vocabulary
            np.savez(tmp, key=np.array(self.key), T=self.T_map_from_view, D=self.descriptors,
                     X=self.points, n=self.counts, words=vocab.words, idf=vocab.idf,
                     view_vectors=vocab.view_vectors)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path: str | Path, key: str, cfg: ViewSearchConfig) -> "ViewIndex | None":
        """The index cached at ``path`` when it is this ``key``'s, else None (a missing,
        unreadable or other index is rebuilt, never trusted)."""
        try:
            # mapped, not read: the search reads the pages of the views it scores
            z = mapped_npz(path)
            if z is None:
                with np.load(path, allow_pickle=False) as stored:
                    z = {name: stored[name] for name in stored.files}
            if str(z["key"]) != key:
                return None
            return cls(key, z["T"], z["D"], z["X"], z["n"], cfg,
                       Vocabulary(z["words"], z["idf"], z["view_vectors"]))
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            log.info("view index cache %s not used: %s", path, exc)
            return None

    def scores(self, descriptors: torch.Tensor, views: np.ndarray | None = None) -> np.ndarray:
        """(len(views),) each view's retrieval score: mutual nearest matches between its first
        ``retrieval_keypoints`` rows and the image's (Q, 128) unit ``descriptors`` with a
        cosine of at least ``min_similarity``. ``views``: which (default: all, in order)."""
        cfg = self.cfg
        q = descriptors.float().cpu()
        R = min(cfg.retrieval_keypoints, self.descriptors.shape[1])
        views = np.arange(self.num_views) if views is None else np.asarray(views, np.int64)
        if len(views) == 0:
            return np.zeros(0, np.int64)

        def score(start: int) -> np.ndarray:
            """(v,) strong mutual matches of views[start:start + v] with the image."""
            chunk = views[start:start + _CHUNK_VIEWS]
            d = torch.from_numpy(self.descriptors[chunk, :R].astype(np.float32))
            v = len(d)
            # padding rows are zero: similarity 0 < min_similarity, so they never count, and
            # a query whose best row is padding has no strong match that could be mutual
            sim = (d.reshape(v * R, -1) @ q.T).reshape(v, R, -1)      # (v, R, Q)
            best, best_q = sim.max(dim=2)                    # (v, R) each row's best query
            best_r = sim.argmax(dim=1)                       # (v, Q) each query's best row
            mutual = torch.gather(best_r, 1, best_q) == torch.arange(R)[None]
            counts = torch.from_numpy(self.counts[chunk])
            valid = torch.arange(R)[None] < counts[:, None]
            return (mutual & (best >= cfg.min_similarity) & valid).sum(dim=1).numpy()
        # the matrix products release the GIL: chunks on two threads use two cores
        with ThreadPoolExecutor(max_workers=2) as pool:
            return np.concatenate(list(pool.map(score, range(0, len(views), _CHUNK_VIEWS))))

    def retrieve(self, keypoints: torch.Tensor, descriptors: torch.Tensor, K: np.ndarray
                 ) -> list[Hypothesis]:
        """Step 3 of ``view_search``'s docstring.

        Args:
            keypoints: (Q, 2) the image's ALIKED keypoints at ``cfg.scale`` (x, y).
            descriptors: (Q, 128) their unit descriptors.
            K: (3, 3) intrinsics of the full-size image.
        Returns:
            hypotheses with at least ``min_inliers`` PnP inliers, most inliers first.
        """
        cfg = self.cfg
        if self.num_views == 0 or len(descriptors) == 0:
            return []
        q = descriptors.float().cpu()                # the index is in host memory
        # the vocabulary's best ranked views, in index order (ties as without the prefilter);
        # a partial index's views, all
        views = (np.arange(self.num_views) if self.vocabulary is None
                 else np.sort(self.vocabulary.rank(q)[:cfg.prefilter_views]))
        scores = self.scores(q, views)
        hypotheses = []
        pixels_all = (keypoints.cpu().numpy().astype(np.float64) + 0.5) / cfg.scale - 0.5
        pnp_cfg = PnPConfig(iterations=cfg.iterations, reprojection_error=cfg.reprojection_px,
                            min_inliers=cfg.min_inliers, refine="cauchy",
                            refine_scale=cfg.reprojection_px)
        for i in np.argsort(-scores, kind="stable")[:cfg.top_views]:
            v = int(views[i])
            n = int(self.counts[v])
            d = torch.from_numpy(self.descriptors[v, :n].astype(np.float32))
            pairs = mutual_topk_mask(d @ q.T, 1).nonzero().numpy()   # (M, 2) (row, query)
            if len(pairs) < cfg.min_inliers:
                continue
            pnp = solve_pnp(pixels_all[pairs[:, 1]], self.points[v, pairs[:, 0]].astype(np.float64),
                            K, pnp_cfg)
            if pnp.registered:
                hypotheses.append(Hypothesis(pnp.T_cam_from_cloud, pnp.num_inliers, v,
                                             int(scores[i])))
        hypotheses.sort(key=lambda h: -h.num_inliers)
        return hypotheses


def _in_order(fn: Callable, items: list, workers: int, stop: Callable[[], bool],
              pause: Callable[[], bool] = lambda: False):
    """``fn(item)`` of every item, yielded in order, computed by ``workers`` daemon threads
    (torch and numpy release the GIL in their kernels: a second thread uses a second core);
    the threads beyond the first wait before their next item while ``pause()`` is True.
    Daemon threads, not an executor's: an interpreter shutting down does not wait for them;
    they stop taking items once ``stop()`` is True or the consumer is gone."""
    if workers <= 1:
        yield from map(fn, items)
        return
    results: list = [None] * len(items)
    ready = [threading.Event() for _ in items]
    counter = itertools.count()
    gone = threading.Event()

    def run(first: bool) -> None:
        while not (gone.is_set() or stop()):
            if not first and pause():
                time.sleep(_PAUSE_POLL_S)
                continue
            i = next(counter)                      # atomic under the GIL
            if i >= len(items):
                return
            try:
                results[i] = (True, fn(items[i]))
            except BaseException as exc:           # re-raised in the consumer
                results[i] = (False, exc)
            ready[i].set()
        for event in ready:                        # stopped: release a waiting consumer
            event.set()
    threads = [threading.Thread(target=run, args=(k == 0,), name="a2si-view-index-worker",
                                daemon=True) for k in range(workers)]
    for thread in threads:
        thread.start()
    try:
        for i in range(len(items)):
            ready[i].wait()
            if results[i] is None:                 # stopped before this item
                return
            ok, value = results[i]
            if not ok:
                raise value
            yield value
    finally:
        gone.set()
        for thread in threads:                     # each ends after its item (< 1 s)
            thread.join()


class Cancelled(Exception):
    """An index build stopped because its map was replaced (``MapViewSearch.forget``)."""
