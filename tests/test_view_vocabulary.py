"""The view search's bag of visual words (a2si_core/view_vocabulary.py): words learnt from the
index's descriptors rank the views that share the image's descriptors first."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from a2si_core.view_vocabulary import Vocabulary, fit_words


def unit(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=-1, keepdims=True)).astype(np.float32)


def clustered(rng, centres: np.ndarray, n: int, noise: float = 0.05) -> np.ndarray:
    """n unit rows near randomly chosen ``centres``."""
    return unit(centres[rng.integers(0, len(centres), n)] + noise * rng.normal(
        size=(n, centres.shape[1])))


def test_the_words_find_the_clusters_and_are_the_same_twice():
    rng = np.random.default_rng(0)
    centres = unit(rng.normal(size=(8, 32)))
    X = clustered(rng, centres, 2000)
    words = fit_words(X, 16, seed=3)
    assert words.shape == (16, 32) and words.dtype == np.float32
    assert np.allclose(np.linalg.norm(words, axis=1), 1.0, atol=1e-5)
    assert (centres @ words.T).max(axis=1).min() > 0.98     # every cluster has its word
    assert np.array_equal(words, fit_words(X, 16, seed=3))
    assert fit_words(X[:5], 16).shape == (5, 32)             # no more words than descriptors
    assert fit_words(X[:0], 16).shape == (0, 32)


def test_views_sharing_the_images_descriptors_rank_first():
    rng = np.random.default_rng(1)
    centres = unit(rng.normal(size=(64, 32)))
    V, L = 30, 40
    counts = rng.integers(10, L + 1, V)
    counts[5] = 0                                            # a view without keypoints
    descriptors = np.zeros((V, L, 32), np.float16)
    for v in range(V):
        own = centres[rng.choice(64, 6, replace=False)]      # each view its few patterns
        descriptors[v, :counts[v]] = clustered(rng, own, counts[v])
    vocab = Vocabulary.build(descriptors, counts, 64)
    assert vocab.view_vectors.shape == (V, 64)
    assert not vocab.view_vectors[5].any()
    assert np.allclose(np.linalg.norm(np.delete(vocab.view_vectors, 5, 0), axis=1), 1.0,
                       atol=1e-5)
    for v in (0, 7, 29):
        query = torch.from_numpy(descriptors[v, :counts[v]].astype(np.float32))
        order = vocab.rank(query)
        assert order[0] == v and sorted(order.tolist()) == list(range(V))
    # the histogram counts every descriptor once
    assert vocab.histogram(descriptors[0, :counts[0]]).sum() == counts[0]


def test_a_check_that_raises_stops_the_build():
    """The index's build passes its cancellation as ``check``: a replaced map stops the
    vocabulary between its steps, not after it."""
    rng = np.random.default_rng(2)
    descriptors = unit(rng.normal(size=(20, 300, 32))).astype(np.float16)
    calls = []

    class Stop(Exception):
        pass

    def check():
        calls.append(1)
        if len(calls) == 3:
            raise Stop

    with pytest.raises(Stop):
        Vocabulary.build(descriptors, np.full(20, 300), 256, check=check)
    assert len(calls) == 3


def test_views_without_keypoints_give_an_order_not_an_error():
    """A textureless map's renderings may have no keypoints at all: no words, and the views
    come back in index order (their scores then decide)."""
    vocab = Vocabulary.build(np.zeros((4, 8, 32), np.float16), np.zeros(4, np.int64), 16)
    assert vocab.words.shape == (0, 32)
    query = torch.nn.functional.normalize(torch.randn(10, 32), dim=1)
    assert vocab.rank(query).tolist() == [0, 1, 2, 3]
