"""Bag of binary words for place recognition, trained on the fly from the map's own keyframes.

A flat vocabulary of ORB descriptors clustered with k-majority (k-means in Hamming space: each
centre is the bitwise majority of its members). Keyframes become tf-idf vectors and are scored
with DBoW2's L1 similarity; an inverted index (word -> keyframes) keeps queries proportional to
the words a keyframe shares. The vocabulary is retrained as the map grows (new places bring new
words) and every keyframe is re-quantised then; nothing is shipped or downloaded.
"""

from __future__ import annotations

from collections.abc import Generator

import cv2
import numpy as np


class Vocabulary:
    """``n_words`` binary centres with idf weights."""

    def __init__(self, centres: np.ndarray, idf: np.ndarray):
        self.centres = centres
        self.idf = idf

    @classmethod
    def train(
        cls,
        descriptors: list[np.ndarray],
        n_words: int = 500,
        iterations: int = 8,
        seed: int = 0,
        max_samples: int = 40_000,
    ) -> tuple[Vocabulary, list[np.ndarray]]:
        """k-majority clustering of the descriptors of several images (one array per image).

        Returns the vocabulary and each image's words (its idf needs them; callers re-quantising
        the same images take them instead of a second pass)."""
        steps = cls.training(descriptors, n_words, iterations, seed, max_samples)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                return done.value

    @classmethod
    def training(
        cls,
        descriptors: list[np.ndarray],
        n_words: int = 500,
        iterations: int = 8,
        seed: int = 0,
        max_samples: int = 40_000,
    ) -> Generator[None, None, tuple[Vocabulary, list[np.ndarray]]]:
        """``train`` in steps of about 0.1 s: the generator pauses after each one and returns what
        ``train`` does, so a busy thread can train in its idle time."""
        rng = np.random.default_rng(seed)
        data = np.concatenate(descriptors)
        if len(data) > max_samples:
            data = data[rng.choice(len(data), max_samples, replace=False)]
        n_words = min(n_words, len(data))
        centres = data[rng.choice(len(data), n_words, replace=False)].copy()
        assign = None
        for _ in range(iterations):
            previous, assign = assign, _nearest(data, centres)
            if previous is not None and np.array_equal(previous, assign):
                break  # converged: the centres would not change
            members = np.bincount(assign, minlength=n_words)
            used = members > 0
            ones = _ones_per_word(data, assign, n_words)
            centres[used] = np.packbits(ones[used] * 2 > members[used, None], axis=1)
            yield
        vocab = cls(centres, np.ones(n_words))
        # idf over the training images: words present in fewer images weigh more
        words, df = [], np.zeros(n_words)
        for i, desc in enumerate(descriptors):
            words.append(vocab.words(desc))
            df[np.unique(words[-1])] += 1
            if i % 16 == 15:
                yield
        vocab.idf = np.log(len(descriptors) / np.maximum(df, 1.0))
        return vocab, words

    def words(self, desc: np.ndarray) -> np.ndarray:
        if len(desc) == 0:
            return np.zeros(0, np.int32)
        return _nearest(desc, self.centres)

    def bow(self, words: np.ndarray) -> dict[int, float]:
        """L1-normalised tf-idf vector as {word: weight}."""
        if len(words) == 0:
            return {}
        ids, counts = np.unique(words, return_counts=True)
        w = counts / len(words) * self.idf[ids]
        total = w.sum()
        if total <= 0:
            return {}
        return dict(zip(ids.tolist(), (w / total).tolist()))


_BYTE_BITS = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).astype(np.float32)  # (256, 8)


def _ones_per_word(data: np.ndarray, assign: np.ndarray, n_words: int) -> np.ndarray:
    """(n_words, 256 bits): how many of each word's members have each bit set.

    A histogram of byte values per (word, byte position), then each value's bits by one product:
    about 3 times faster than summing unpacked bits (exact: counts stay far below 2**24)."""
    n_bytes = data.shape[1]
    cells = (assign[:, None] * n_bytes + np.arange(n_bytes)) * 256 + data
    histogram = np.bincount(cells.ravel(), minlength=n_words * n_bytes * 256).astype(np.float32)
    return (histogram.reshape(n_words * n_bytes, 256) @ _BYTE_BITS).reshape(n_words, 8 * n_bytes)


def _nearest(desc: np.ndarray, centres: np.ndarray) -> np.ndarray:
    _, nn = cv2.batchDistance(desc, centres, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
    return nn[:, 0].astype(np.int32)


def score(a: dict[int, float], b: dict[int, float]) -> float:
    """DBoW2's L1 score between two L1-normalised vectors: 1 identical, 0 disjoint."""
    if len(a) > len(b):
        a, b = b, a
    s = 0.0
    for word, wa in a.items():
        wb = b.get(word)
        if wb is not None:
            s += abs(wa - wb) - wa - wb
    return -0.5 * s


class Database:
    """Inverted index from words to the keyframes that contain them."""

    def __init__(self) -> None:
        self.index: dict[int, set[int]] = {}
        self.vectors: dict[int, dict[int, float]] = {}

    def add(self, kf_id: int, vector: dict[int, float]) -> None:
        self.vectors[kf_id] = vector
        for word in vector:
            self.index.setdefault(word, set()).add(kf_id)

    def remove(self, kf_id: int) -> None:
        for word in self.vectors.pop(kf_id, {}):
            self.index[word].discard(kf_id)

    def clear(self) -> None:
        self.index.clear()
        self.vectors.clear()

    def query(
        self, vector: dict[int, float], exclude: set[int] = frozenset(), min_common: float = 0.8, max_results: int = 20
    ) -> list[tuple[float, int]]:
        """Keyframes (score, id), best first, among those sharing many words with ``vector``.

        As in DBoW2/ORB-SLAM, only keyframes sharing at least ``min_common`` times the largest
        number of shared words are scored.
        """
        common: dict[int, int] = {}
        for word in vector:
            for kf_id in self.index.get(word, ()):
                if kf_id not in exclude:
                    common[kf_id] = common.get(kf_id, 0) + 1
        if not common:
            return []
        threshold = min_common * max(common.values())
        scored = [(score(vector, self.vectors[k]), k) for k, n in common.items() if n >= threshold]
        scored.sort(reverse=True)
        return scored[:max_results]
