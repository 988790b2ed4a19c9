"""Image retrieval without an extra network: VLAD over plloc's own local descriptors.

``VLAD.fit`` learns a k-means vocabulary on (a sample of) the database descriptors;
``encode`` aggregates an image's descriptors into an intra-normalised, power-normalised,
L2-normalised VLAD vector; ``top_k`` ranks database images by cosine similarity.
"""

from __future__ import annotations

import numpy as np


class VLAD:
    def __init__(self, centers: np.ndarray):
        self.centers = np.asarray(centers, np.float32)

    @classmethod
    def fit(
        cls, descriptors: list[np.ndarray], k: int = 64, max_samples: int = 50_000, seed: int = 0
    ) -> VLAD:
        from scipy.cluster.vq import kmeans2

        parts = [d for d in descriptors if len(d)]
        sizes = np.array([len(d) for d in parts], np.int64)
        total = int(sizes.sum())
        if total < k:
            raise ValueError(f"Need at least {k} descriptors to learn a VLAD vocabulary, got {total}.")
        rng = np.random.default_rng(seed)
        if total > max_samples:  # the rows of the concatenation, gathered without building it
            rows = rng.choice(total, max_samples, replace=False)
            offsets = np.concatenate([[0], np.cumsum(sizes)])
            part = np.searchsorted(offsets, rows, side="right") - 1
            data = np.empty((len(rows), parts[0].shape[1]), np.float32)
            order = np.argsort(part, kind="stable")
            bounds = np.searchsorted(part[order], np.arange(len(parts) + 1))
            for q in range(len(parts)):
                sel = order[bounds[q] : bounds[q + 1]]
                if len(sel):
                    data[sel] = parts[q][rows[sel] - offsets[q]]
        else:
            data = np.concatenate(parts).astype(np.float32)
        centers, _ = kmeans2(data.astype(np.float64), k, minit="++", seed=seed, iter=20)
        return cls(centers)

    def encode(self, desc: np.ndarray) -> np.ndarray:
        k, d = self.centers.shape
        v = np.zeros((k, d), np.float32)
        if len(desc):
            desc = np.asarray(desc, np.float32)
            assign = np.argmax(desc @ self.centers.T, axis=1)
            np.add.at(v, assign, desc - self.centers[assign])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)  # intra-normalisation
        v = np.sign(v) * np.sqrt(np.abs(v))
        v = v.reshape(-1)
        return v / max(float(np.linalg.norm(v)), 1e-12)

    def top_k(self, query: np.ndarray, database: np.ndarray, names: list[str], k: int) -> list[str]:
        sim = np.asarray(database) @ query
        return [names[i] for i in np.argsort(-sim)[:k]]
