"""Loop-closing candidates by image retrieval: a bag of visual words over the keyframes' SIFT descriptors.

No vocabulary is shipped (none can be fetched offline), so one is learnt from the sequence itself:
k-means (fixed seed) on a sample of the descriptors, then every image is a tf-idf weighted,
L2-normalised histogram of its words and two images are as similar as the cosine of their histograms.
Each keyframe is matched with its ``top_k`` most similar keyframes that are at least ``min_gap``
keyframes away (the sequential pairs cover the nearer ones), so loop pairs grow linearly with the
keyframes instead of quadratically.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

#: descriptors sampled to learn the vocabulary
VOCAB_SAMPLE = 20000


def learn_vocabulary(descriptors: Sequence[NDArray], words: int, seed: int = 0, iterations: int = 10
                     ) -> NDArray[np.float32]:
    """``words`` cluster centres (``words``, D) of a sample of the stacked descriptors (Lloyd's k-means
    from randomly chosen descriptors, fixed seed)."""
    allx = np.concatenate([np.asarray(d, dtype=np.float32) for d in descriptors if len(d)], axis=0)
    rng = np.random.default_rng(seed)
    if len(allx) > VOCAB_SAMPLE:
        allx = allx[rng.choice(len(allx), VOCAB_SAMPLE, replace=False)]
    k = int(min(words, max(1, len(allx) // 4)))
    centres = allx[rng.choice(len(allx), k, replace=False)].copy()
    for _ in range(iterations):
        w = assign_words(allx, centres)
        counts = np.bincount(w, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, w, allx)
        filled = counts > 0
        centres[filled] = sums[filled] / counts[filled, None]
    return centres


def assign_words(desc: NDArray, vocab: NDArray[np.float32]) -> NDArray[np.int64]:
    """Index of the nearest word of every descriptor row."""
    x = np.asarray(desc, dtype=np.float32)
    if len(x) == 0:
        return np.empty(0, dtype=np.int64)
    d2 = (x * x).sum(1)[:, None] - 2.0 * x @ vocab.T + (vocab * vocab).sum(1)[None, :]
    return np.argmin(d2, axis=1).astype(np.int64)


def bow_vectors(descriptors: Sequence[NDArray], words: int = 256, seed: int = 0) -> NDArray[np.float64]:
    """tf-idf bag-of-words vectors (one L2-normalised row per image) of the images' descriptors."""
    n = len(descriptors)
    if n == 0:
        return np.empty((0, 0))
    vocab = learn_vocabulary(descriptors, words, seed)
    k = len(vocab)
    H = np.zeros((n, k))
    for i, d in enumerate(descriptors):
        w = assign_words(d, vocab)
        if len(w):
            H[i] = np.bincount(w, minlength=k) / len(w)
    df = np.count_nonzero(H, axis=0)
    idf = np.log(n / np.maximum(df, 1))
    V = H * idf[None, :]
    norm = np.linalg.norm(V, axis=1, keepdims=True)
    return V / np.where(norm > 0, norm, 1.0)


def retrieval_pairs(vectors: NDArray[np.float64], top_k: int, min_gap: int) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``i < j``: each row's ``top_k`` most similar rows at least ``min_gap`` away."""
    n = len(vectors)
    if top_k <= 0 or n < 2:
        return []
    S = vectors @ vectors.T
    idx = np.arange(n)
    out: set[tuple[int, int]] = set()
    for i in range(n):
        far = np.abs(idx - i) >= max(1, min_gap)
        cand = idx[far]
        if len(cand) == 0:
            continue
        best = cand[np.argsort(-S[i, cand], kind="stable")[:top_k]]
        for j in best:
            if S[i, j] > 0:
                out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)
