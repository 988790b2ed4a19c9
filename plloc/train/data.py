"""Training samples: random homography crops of the training images with their DF.

A sample is (image 3 x S x S float in [0, 1], df S x S in pixels, df_valid S x S bool).
The pseudo-GT DF is warped with the same homography and its values are rescaled by the
local stretch of the homography, so that it stays a distance in the crop's pixels.
"""

from __future__ import annotations

import collections
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch

from ..image import IMAGE_EXTENSIONS
from .homography import HomographyParams, local_scale, random_homography


def find_images(roots: list[str | Path], exclude: list[str] = ()) -> dict[str, Path]:
    """Images under the given folders, keyed by 'root-name/relative-path'."""
    out: dict[str, Path] = {}
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"Training image folder not found: {root}. Fix 'images' in the config.")
        for p in sorted(root.rglob("*")):
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                key = f"{root.name}/{p.relative_to(root).as_posix()}"
                if not any(e in key for e in exclude):
                    out[key] = p
    if not out:
        raise FileNotFoundError(f"No images found under {list(map(str, roots))}.")
    return out


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness/contrast/gamma jitter, Gaussian noise and occasional blur (float [0,1])."""
    x = img.astype(np.float32) / 255.0
    x = x * rng.uniform(0.7, 1.3) + rng.uniform(-0.15, 0.15)
    x = np.clip(x, 0, 1) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.2))
    if rng.random() < 0.5:
        x = x + rng.normal(0, rng.uniform(0.0, 0.03), x.shape).astype(np.float32)
    return np.clip(x, 0, 1)


def warp_sample(
    img: np.ndarray,
    df: np.ndarray,
    rng: np.random.Generator,
    size: int,
    params: HomographyParams,
    augment: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One crop: (image S x S x 3 float, df S x S, valid S x S, H source->crop)."""
    h, w = img.shape[:2]
    H = random_homography(rng, (h, w), (size, size), params)
    warped = cv2.warpPerspective(img, H, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    valid_src = np.isfinite(df).astype(np.uint8)
    dfw = cv2.warpPerspective(np.nan_to_num(df, nan=5.0), H, (size, size), flags=cv2.INTER_LINEAR)
    valid = cv2.warpPerspective(valid_src, H, (size, size), flags=cv2.INTER_NEAREST) > 0
    # distances stretch by the local scale of H (evaluated at each crop pixel)
    ys, xs = np.mgrid[0:size, 0:size]
    src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    Hinv = np.linalg.inv(H)
    scale = 1.0 / local_scale(Hinv, src).reshape(size, size)
    dfw = (dfw * scale).astype(np.float32)
    x = photometric(warped, rng) if augment else warped.astype(np.float32) / 255.0
    return x, dfw, valid, H


class TrainSet:
    """All training images and their DF in memory (a few hundred small images)."""

    def __init__(self, images: dict[str, np.ndarray], fields: dict[str, np.ndarray]):
        missing = sorted(set(images) - set(fields))
        if missing:
            raise KeyError(f"No pseudo-GT distance field for {missing[:3]}; rebuild the DF cache.")
        self.names = sorted(images)
        self.images, self.fields = images, fields

    def batch(
        self,
        rng: np.random.Generator,
        batch_size: int,
        size: int,
        params: HomographyParams,
        pairs: bool = False,
    ) -> dict[str, torch.Tensor]:
        """batch_size warped crops; with ``pairs``, crops 2k and 2k+1 are two warps of the
        same image and ``H`` (B/2 x 3 x 3) maps crop 2k's pixels to crop 2k+1's."""
        imgs, dfs, valids, hs = [], [], [], []
        n = batch_size // 2 if pairs else batch_size
        picks = rng.integers(0, len(self.names), n)
        for i in np.repeat(picks, 2) if pairs else picks:
            name = self.names[i]
            x, df, valid, H = warp_sample(
                self.images[name], self.fields[name].astype(np.float32), rng, size, params
            )
            imgs.append(x)
            dfs.append(df)
            valids.append(valid)
            hs.append(H)
        out = {
            "image": torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(),
            "df": torch.from_numpy(np.stack(dfs))[:, None],
            "df_valid": torch.from_numpy(np.stack(valids))[:, None],
        }
        if pairs:
            out["H"] = torch.from_numpy(
                np.stack([hs[k + 1] @ np.linalg.inv(hs[k]) for k in range(0, len(hs), 2)])
            )
        return out


class StepBatches(torch.utils.data.Dataset):
    """Item k: batch k of a run, drawn from its own generator (seed, k), so that any number of
    loader processes, and a resumed run, give the same batches (``batch_seeding: "per_step"``)."""

    def __init__(self, train_set: TrainSet, seed: int, batch_size: int, size: int, params, pairs: bool):
        self.train_set, self.seed, self.args = train_set, seed, (batch_size, size, params, pairs)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        batch_size, size, params, pairs = self.args
        rng = np.random.default_rng([self.seed, 0xBA7C, int(k)])
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # OpenCV's warps round differently when split over threads
        try:
            return self.train_set.batch(rng, batch_size, size, params, pairs=pairs)
        finally:
            cv2.setNumThreads(threads)


_WORKER_BATCHES: StepBatches | None = None  # a loader process's dataset


def _worker_start(dataset: StepBatches) -> None:
    global _WORKER_BATCHES
    torch.set_num_threads(1)
    _WORKER_BATCHES = dataset


def _worker_batch(k: int) -> dict[str, np.ndarray]:
    # numpy, not tensors: tensors would travel through shared memory (/dev/shm), which a
    # container may keep small; arrays travel through the pipe
    return {key: v.numpy() for key, v in _WORKER_BATCHES[k].items()}


def step_batches(dataset: StepBatches, start: int, workers: int, ahead: int = 2):
    """Batches start, start + 1, ... of ``dataset``, built by ``workers`` processes up to
    ``ahead`` batches per process ahead of their use (in this process when 0). Close the
    iterator to stop the processes."""
    if workers == 0:
        k = start
        while True:
            yield dataset[k]
            k += 1
    # spawn, not fork: a fork of a process whose thread pools hold a lock can deadlock
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_start, initargs=(dataset,)) as pool:
        queue = collections.deque(
            pool.submit(_worker_batch, k) for k in range(start, start + workers * ahead)
        )
        k = start + len(queue)
        try:
            while True:
                batch = queue.popleft().result()
                queue.append(pool.submit(_worker_batch, k))
                k += 1
                yield {key: torch.from_numpy(v) for key, v in batch.items()}
        finally:
            for f in queue:
                f.cancel()

