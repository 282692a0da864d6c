"""A visual vocabulary of a view index's ALIKED descriptors: bag-of-words retrieval.

Why: the view search scores every view of a map by its strong mutual matches with the image
(``ViewIndex.scores``), which costs a (256 x 1,024) similarity block per view: ~1.4 s for
1,000 views on this 2-core CPU, most of a search. A bag of visual words (Sivic and Zisserman,
"Video Google", 2003; DBoW in ORB-SLAM) ranks all views in milliseconds, and only the best
ranked ones are then scored by their matches (``ViewSearchConfig.prefilter_views``).

The words are learnt per index, from its own descriptors (spherical k-means, seeded): the map
brings its vocabulary, and nothing trained elsewhere is needed. A view is the tf-idf weighted
histogram of its keypoints' words, L2-normalised; an image is ranked against the views by the
cosine of its own histogram with theirs.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
import torch

# Descriptors the k-means learns from (a seeded sample of the index's), how many of them
# draw its first centres (k-means++ seeding is sequential: one pass per word) and its rounds.
_FIT_SAMPLES = 50_000
_SEED_SAMPLES = 16_000
_FIT_ROUNDS = 10
# Descriptors assigned to words per matrix product (a (4,096 x 128) @ (128 x words) block),
# and the threads sharing the blocks (the products release the GIL: two use two cores).
_ASSIGN_BLOCK = 4096
_ASSIGN_THREADS = 2


def _go_on() -> None:
    """The default ``check``: never stops."""


def fit_words(descriptors: np.ndarray, num_words: int, seed: int = 0,
              check: Callable[[], None] = _go_on) -> np.ndarray:
    """(W, D) float32 unit word centres of (N, D) unit ``descriptors`` (any float type) by
    spherical k-means (W = min(num_words, N)); the same descriptors and seed give the same
    words. ``check`` is called between steps (a fraction of a second apart); whatever it
    raises stops the fit."""
    if len(descriptors) == 0:
        return np.zeros((0, descriptors.shape[1]), np.float32)
    g = torch.Generator().manual_seed(seed)
    # the sample alone in float32: all of an index's descriptors would be ~350 MB more
    sample = torch.randperm(len(descriptors), generator=g)[:_FIT_SAMPLES].numpy()
    X = torch.from_numpy(np.asarray(descriptors[sample], np.float32))
    k = min(num_words, len(X))
    centres = _seed_centres(X[:max(_SEED_SAMPLES, k)], k, g, check)
    for _ in range(_FIT_ROUNDS):
        assigned = _assign(X, centres, check)
        sums = torch.zeros_like(centres).index_add_(0, assigned, X)
        filled = sums.norm(dim=1) > 0          # a word nothing chose keeps its centre
        centres[filled] = torch.nn.functional.normalize(sums[filled], dim=1)
    return centres.numpy()


def _seed_centres(X: torch.Tensor, k: int, g: torch.Generator, check: Callable[[], None]
                  ) -> torch.Tensor:
    """k rows of X by k-means++ seeding (each next centre drawn with probability growing with
    its distance to the nearest chosen one), so no two clusters start as one word."""
    chosen = [int(torch.randint(len(X), (1,), generator=g))]
    nearest = 1.0 - X @ X[chosen[0]]                  # 1 - cosine: half the squared distance
    for j in range(k - 1):
        if j % 64 == 0:
            check()
        weights = nearest.clamp_min(0)
        i = int(torch.multinomial(weights, 1, generator=g)) if weights.sum() > 0 else \
            int(torch.randint(len(X), (1,), generator=g))
        chosen.append(i)
        nearest = torch.minimum(nearest, 1.0 - X @ X[i])
    return X[chosen].clone()


def _assign(X, centres: torch.Tensor, check: Callable[[], None] = _go_on) -> torch.Tensor:
    """(N,) the nearest centre (largest cosine) of each row of X ((N, D) torch, or numpy of
    any float type, converted a block at a time); ``check`` before each block."""
    if len(X) == 0:
        return torch.zeros(0, dtype=torch.long)

    def block(start: int) -> torch.Tensor:
        check()
        rows = X[start:start + _ASSIGN_BLOCK]
        rows = torch.from_numpy(rows.astype(np.float32)) if isinstance(rows, np.ndarray) \
            else rows.float()
        return (rows @ centres.T).argmax(dim=1)
    starts = range(0, len(X), _ASSIGN_BLOCK)
    if len(starts) == 1:
        return block(0)
    with ThreadPoolExecutor(max_workers=_ASSIGN_THREADS) as pool:
        return torch.cat(list(pool.map(block, starts)))


class Vocabulary:
    """Visual words and the views' tf-idf vectors.

    Arrays (W words, V views): ``words`` (W, D) float32 unit centres; ``idf`` (W,) float32;
    ``view_vectors`` (V, W) float32, each view's L2-normalised tf-idf histogram.
    """

    def __init__(self, words: np.ndarray, idf: np.ndarray, view_vectors: np.ndarray):
        self.words, self.idf, self.view_vectors = words, idf, view_vectors
        self._words_t = torch.from_numpy(np.asarray(words, np.float32))

    @classmethod
    def build(cls, descriptors: np.ndarray, counts: np.ndarray, num_words: int,
              seed: int = 0, check: Callable[[], None] = _go_on) -> "Vocabulary":
        """Words of (V, L, D) padded view ``descriptors`` (``counts`` (V,) valid rows each)
        and every view's vector (``check``: as ``fit_words``'s; ~15 s for a kitchen's
        index here)."""
        V, L, D = descriptors.shape
        valid = np.arange(L)[None] < np.asarray(counts)[:, None]
        rows = descriptors[valid]                           # (M, D) in view order
        words = fit_words(rows, num_words, seed, check)
        hist = np.zeros((V, len(words)), np.float32)
        if len(words):
            np.add.at(hist, (np.nonzero(valid)[0],
                             _assign(rows, torch.from_numpy(words), check).numpy()), 1.0)
        # idf: a word in every view says nothing about which view; +1 keeps it finite
        idf = np.log((V + 1) / ((hist > 0).sum(axis=0) + 1)).astype(np.float32)
        return cls(words, idf, _unit_rows(hist * idf))

    def histogram(self, descriptors) -> np.ndarray:
        """(W,) float32 word counts of (Q, D) descriptors (numpy or torch)."""
        return np.bincount(_assign(descriptors, self._words_t).numpy(),
                           minlength=len(self.words)).astype(np.float32)

    def rank(self, descriptors) -> np.ndarray:
        """(V,) the views, most similar to the image's (Q, D) ``descriptors`` first (in index
        order when there are no words: an index whose views have no keypoints)."""
        if len(self.words) == 0:
            return np.arange(len(self.view_vectors))
        q = _unit_rows((self.histogram(descriptors) * self.idf)[None])[0]
        return np.argsort(-(self.view_vectors @ q), kind="stable")


def _unit_rows(a: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (all-zero rows stay zero)."""
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    return (a / np.where(norm > 0, norm, 1.0)).astype(np.float32)
