"""Training options: ``TrainConfig`` (a JSON file of any subset of its keys) and its checks.

Strict: an unknown or misspelt key, a value of the wrong type or out of range is refused with the
valid choices before any data or teacher is loaded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..config import check_choice, check_range, check_types, config_from_dict
from ..runtime import data_root

# how a training config names the data folder in its paths (replaced by ``data_root()``)
DATA = "${PLLOC_DATA}"


def resolve_config_path(p: str, base: Path) -> str:
    """A path of a training config: ``${PLLOC_DATA}`` replaced by the data folder, relative
    paths taken from ``base`` (the config file's folder)."""
    q = Path(p.replace(DATA, str(data_root())))
    return str(q if q.is_absolute() else (base / q).resolve())


# options a checkpoint may lack, with what the runs before the option existed did
BEFORE_OPTION = {"crop_aspect": "source"}


@dataclass
class TrainConfig:
    """Training options (a JSON file with any subset of these keys). Paths are relative to the
    file; ``${PLLOC_DATA}`` in a path is the data folder (``plloc.runtime.data_root``)."""

    images: list[str] = field(default_factory=lambda: [f"{DATA}/train"])
    holdout: list[str] = field(default_factory=lambda: ["bsds500/test/1"])  # name substrings
    exclude: list[str] = field(default_factory=list)  # name substrings left out entirely
    desc_teacher: str = f"{DATA}/teachers/aliked-n32.pth"
    heat_teachers: list[str] = field(
        default_factory=lambda: [f"{DATA}/teachers/aliked-n32.pth", f"{DATA}/teachers/aliked-n16.pth"]
    )
    df_cache: str = "runs/df_cache.h5"
    df_warps: int = 32
    df_max_side: int = 640
    df_min: float = 0.1
    df_seed: int = 0  # seed of the pseudo-GT warps (one cache serves every stage)
    out: str = "runs/upal"
    init: str | None = None  # start a fresh run from this checkpoint's weights (fine-tuning)
    steps: int = 2000
    batch_size: int = 4
    crop: int = 256
    lr: float = 1e-3
    lr_min: float = 5e-5
    warmup: int = 100
    weight_decay: float = 0.0
    lambda_bce: float = 200.0
    w_heat: float = 1.0
    w_df: float = 1.0
    w_desc: float = 2.0
    # cross-view contrastive loss (beyond the paper): batches of warp pairs, InfoNCE
    # between the student's descriptors at its keypoints and at their GT projections
    w_desc_nce: float = 0.0
    desc_nce_temperature: float = 0.05
    # keypoint reprojection (ALIKED): mutual nearest keypoints within reproj_max_dist px
    w_reproj: float = 0.0
    reproj_max_dist: float = 3.0
    # keypoint placement (beyond the paper): the student's soft-argmax in the windows of the
    # teacher's top desc_keypoints NMS maxima should land on the teacher's sub-pixel keypoints
    w_kp: float = 0.0
    desc_keypoints: int = 1000
    nms_radius: int = 2
    max_rotation: float = 0.8
    full_rotation_prob: float = 0.0
    perspective: float = 0.2
    patch_ratio: float = 0.8
    scale_std: float = 0.15
    scale_range: list[float] | None = None  # log-uniform scale factor instead of scale_std
    # "output": square source patches for the square crops (no anisotropic stretch);
    # "source": patches with the training image's aspect ratio squeezed onto the square crop
    # (stages 1-4 of the shipped weights; a checkpoint without this key was trained so)
    crop_aspect: str = "output"
    eval_every: int = 100
    ckpt_every: int = 50
    keep_every: int = 0  # also keep a copy of the weights every this many steps and at the last (selection)
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"  # auto: bf16 autocast where supported, fp32 otherwise
    threads: int = 0  # torch CPU threads; 0 = torch's default
    # exponential moving average of the weights (beyond the paper): after each step
    # ema = d * ema + (1 - d) * weights; d = ema_decay from an ``init`` (the average starts at the
    # init's weights), min(ema_decay, (1 + step) / (10 + step)) from random weights; 0: off
    ema_decay: float = 0.0
    # how batch k is drawn: "stream": from one generator advanced by every batch (stages 1-5 of
    # the shipped weights); "per_step": from its own generator (seed, k), so that the batches are the same
    # whatever ``loader_workers`` and whether the run was resumed
    batch_seeding: str = "stream"
    # processes that build the batches ahead of the training step (a GPU waits on one process:
    # a 16-crop batch takes ~0.35 s of CPU); 0: built in the training process. Needs "per_step".
    loader_workers: int = 0
    # train for about this many minutes (0: off): after the first steps of the run are timed, the
    # number of steps (lr schedule included) is fixed so that the run ends within the budget,
    # capped by ``steps``, and kept by a resume
    time_budget_min: float = 0.0
    # processes that compute a missing pseudo-GT cache (0: min(2, CPU count)); results do not depend on it
    df_workers: int = 0
    # train only the parameters of these top-level modules (e.g. the score head
    # "keypoint_and_junction_branch"); the others stay frozen, in eval mode. None: all.
    trainable: list[str] | None = None

    @classmethod
    def from_file(cls, path: str | Path, **overrides) -> TrainConfig:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"Training config not found: {path}.")
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"Training config {path} is not valid JSON: {e}.") from None
        if not isinstance(raw, dict):
            raise ValueError(
                f"Training config {path} holds a JSON {type(raw).__name__}, not an object of options: "
                'write it as {"option": value, ...} (e.g. {"steps": 2000}).'
            )
        raw.update({k: v for k, v in overrides.items() if v is not None})
        conf = cls.from_dict(raw)
        base = path.resolve().parent

        def rel(p: str) -> str:
            return resolve_config_path(p, base)

        conf.images = [rel(p) for p in conf.images]
        conf.desc_teacher = rel(conf.desc_teacher)
        conf.heat_teachers = [rel(p) for p in conf.heat_teachers]
        conf.df_cache, conf.out = rel(conf.df_cache), rel(conf.out)
        conf.init = None if conf.init is None else rel(conf.init)
        return conf

    @classmethod
    def from_dict(cls, raw: dict) -> TrainConfig:
        return config_from_dict(cls, raw, "training")

    def check(self) -> None:
        """Refuse option values the trainer cannot use (without loading any data)."""
        check_types(self)
        check_trainable(self.trainable)
        device_for(self.device, check_available=False)  # a misspelt device fails before the data
        check_range(self.steps, "steps", 1)
        check_range(self.batch_size, "batch_size", 1)
        if wants_pairs(self) and self.batch_size % 2:
            raise ValueError(
                f"batch_size {self.batch_size} must be even: the losses on warp pairs (w_desc_nce, w_reproj) "
                f"train on pairs of crops; use e.g. {self.batch_size + 1}."
            )
        if self.crop < MIN_CROP:
            raise ValueError(
                f"crop must be >= {MIN_CROP} px (the encoder downsamples {MIN_CROP}x: a smaller crop is "
                f"mostly padding at its coarsest level), got {self.crop}: use e.g. 256."
            )
        check_choice(self.crop_aspect, ("output", "source"), "crop_aspect")
        check_choice(self.batch_seeding, ("stream", "per_step"), "batch_seeding")
        check_range(self.loader_workers, "loader_workers", 0)
        check_range(self.df_workers, "df_workers", 0)
        check_range(self.time_budget_min, "time_budget_min", 0.0)
        if self.loader_workers > 0 and self.batch_seeding != "per_step":
            raise ValueError(
                f'loader_workers {self.loader_workers} needs "batch_seeding": "per_step" (batches '
                "built by several processes cannot follow one generator); add it, or set loader_workers 0."
            )
        if self.time_budget_min > 0 and self.warmup < BUDGET_PROBE[1]:
            raise ValueError(
                f"time_budget_min needs warmup >= {BUDGET_PROBE[1]} steps (the steps are timed during the "
                f"warm-up, whose lr does not depend on the number of steps); got warmup {self.warmup}."
            )
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(
                f"ema_decay must be in [0, 1) (0: no average), got {self.ema_decay}: use e.g. 0.995."
            )


# time_budget_min: steps [a, b) of a run's first session are timed (a: past the first steps'
# one-off costs and the batches the loader processes built before them), and the number of
# steps is fixed at step b
BUDGET_PROBE = (50, 100)
# the share of the budget given to training steps (the rest: held-out checks, checkpoints)
BUDGET_SHARE = 0.92


# the smallest training crop: the encoder's coarsest level is 1/32 of the crop
MIN_CROP = 32


def device_for(name: str, check_available: bool = True) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"unknown device {name!r}; use cpu, cuda or cuda:N (or auto; mps untested).")
    if check_available and dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} was asked for but CUDA is not available; use cpu or auto.")
    return dev


def check_max_minutes(max_minutes: float | None) -> None:
    if max_minutes is not None and not max_minutes >= 0:  # (NaN too)
        raise ValueError(
            f"max_minutes (--max-minutes) must be >= 0, got {max_minutes}: give the minutes after which "
            "training stops and checkpoints, or leave it out for no limit."
        )


def wants_pairs(conf: TrainConfig) -> bool:
    """Whether the losses need batches of warp pairs (crops 2k and 2k+1 of one image)."""
    return conf.w_desc_nce > 0 or conf.w_reproj > 0


def check_trainable(names) -> None:
    from ..models.upal import UPAL

    modules = [n for n, _ in UPAL().named_children()]
    if names is not None and (
        not isinstance(names, list)
        or not names
        or any(not isinstance(n, str) or n not in modules for n in names)
    ):
        raise ValueError(
            f"trainable {names!r}: give a list of one or more of {', '.join(modules)}, "
            "or leave it out to train everything."
        )
