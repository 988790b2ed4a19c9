"""Distillation of the UPAL network from ALIKED teachers and a pseudo-GT distance field.

Losses (upal-spec section A):
* heatmap: weighted BCE -lambda*t*log(s+eps) - (1-t)*log(1-s+eps), lambda = 200, mean over
  pixels; t = element-wise max of the teachers' score maps;
* distance field: L1 between D_n = -log(D/r + 1e-6) of prediction and pseudo-GT on the
  pixels where the pseudo-GT D < r (GT distances are floored at ``df_min`` px);
* descriptors: L1 (summed over the 128 dims, mean over points) against the descriptor
  teacher's SDDH descriptors at the student's top-k keypoints (detached); ``desc_loss``
  "cos" uses 1 - cosine similarity instead (beyond the paper).

Beyond the paper (off unless their weights are set): a cross-view InfoNCE term on the
descriptors (``w_desc_nce``) and ALIKED's keypoint reprojection term (``w_reproj``: the
soft-argmax keypoints of one warp, mapped into the other, should land on that warp's
keypoints), both on batches of warp pairs; keypoint placement (``w_kp``: in the windows of
the teacher's NMS maxima the student's soft-argmax should give the teacher's sub-pixel
keypoints); keypoint reliability (``w_rel``, R2D2-like: the score at a keypoint should say
whether its descriptor finds the right keypoint in the other warp); keeping the distance field
of the ``init`` weights (``w_df_keep``: L1 to a frozen copy's, so that a stage trained for the
points keeps the lines); harder InfoNCE negatives (``desc_nce_detected``: the other warp's
detections); match distillation (``w_desc_match``: the descriptor teacher's matching
distributions between the two warps, KL over rows and columns); a cross-view descriptor
target (``desc_cross_target``: the teacher's descriptors at a keypoint and at its GT projection
in the other warp, averaged); and a feature hint
(``w_feat``, FitNets-style):
a 1x1 adapter of the student's Fn should give ``feat_teacher``'s Fn (per-pixel cosine), so
the encoder learns what the teacher's score head reads, not only its output. The adapter
lives in the trainer (its checkpoints' ``train_state``), never in the exported model.

``emulate_bf16_defects`` (a diagnostic) trains with the two bf16 defects that stages 1-3 of the
shipped weights had, on purpose (``plloc.models.upal.emulate_bf16_defects``).

``ema_decay`` > 0 keeps an exponential moving average of the weights (BatchNorm statistics
included) next to the trained ones; every kept checkpoint is then also written as
``step_XXXXXX_ema.pt``, and the held-out check reports both.

``trainable`` limits training to some top-level modules (e.g. only the score head); the
others keep their weights and BatchNorm statistics.

Runs on CPU (bf16 autocast) or CUDA; resumes from ``<out>/last.pt``; evaluates on held-out
images (synthetic homography pairs, never the evaluation scenes) every ``eval_every`` steps.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..config import check_choice, check_range, check_types, config_from_dict
from ..evaluation import point_errors
from ..io import digest, same_path
from ..matching import match_points
from ..models.upal import (
    DF_RADIUS,
    UPAL,
    dkd,
    emulate_bf16_defects,
    nms_cells,
    soft_argmax_at,
    window_patches,
)
from ..models.weights import load_network, sha256, unreadable_checkpoint_reason
from .homography import HomographyParams

CHECKPOINT_VERSION = 1


@dataclass
class TrainConfig:
    """Training options (a JSON file with any subset of these keys; paths relative to it)."""

    images: list[str] = field(default_factory=lambda: ["../shared/data/train"])
    holdout: list[str] = field(default_factory=lambda: ["bsds500/test/1"])  # name substrings
    exclude: list[str] = field(default_factory=list)  # name substrings left out entirely
    desc_teacher: str = "../shared/data/teachers/aliked-n32.pth"
    heat_teachers: list[str] = field(
        default_factory=lambda: [
            "../shared/data/teachers/aliked-n32.pth",
            "../shared/data/teachers/aliked-n16.pth",
        ]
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
    # keep the distance field (beyond the paper, learning-without-forgetting): L1 between the
    # student's -log(D / r) and that of the ``init`` weights (a frozen copy) at every pixel, so
    # that a whole-network stage trained for the points keeps the lines it started with
    w_df_keep: float = 0.0
    w_desc: float = 2.0
    # "l1": L1 summed over the 128 dims (the paper's); "cos": 1 - cosine similarity (what
    # matching compares), beyond the paper
    desc_loss: str = "l1"
    # cross-view contrastive loss (beyond the paper): batches of warp pairs, InfoNCE
    # between the student's descriptors at its keypoints and at their GT projections
    w_desc_nce: float = 0.0
    desc_nce_temperature: float = 0.05
    # harder negatives for it (beyond the paper): the other warp's own detected keypoints join
    # the negatives (those that mutual-NN matching must reject), except the ones within
    # desc_nce_ignore px of the GT projection (the same point, detected a little apart)
    desc_nce_detected: bool = False
    desc_nce_ignore: float = 3.0
    # match distillation (beyond the paper): KL from the descriptor teacher's matching
    # distributions (softmax over the other warp's detected keypoints of its descriptor
    # similarities, rows and columns) to the student's, at the same keypoints; it teaches
    # which candidates are confusable, not only where each descriptor should point
    w_desc_match: float = 0.0
    desc_match_temperature: float = 0.05
    # cross-view descriptor target (beyond the paper): in batches of warp pairs, the descriptor
    # teacher's target at a keypoint is the normalised mean of the teacher's descriptor there and
    # at its GT projection in the other warp (where that falls inside the crop), so that the
    # student is asked for what the teacher sees in both views rather than in one
    desc_cross_target: bool = False
    # keypoint reprojection (ALIKED): mutual nearest keypoints within reproj_max_dist px
    w_reproj: float = 0.0
    reproj_max_dist: float = 3.0
    # keypoint reliability (beyond the paper, R2D2-like): the score at each keypoint of one warp
    # (its NMS cell) should say whether its descriptor's nearest neighbour among the other
    # warp's keypoints is the right one (within rel_max_dist px of its GT projection); BCE
    # only on warp pairs whose relative rotation (deg) and scale at the crop centre are within
    # rel_max_rotation and 1 / rel_max_scale .. rel_max_scale: the descriptors are not invariant
    # beyond that, and every keypoint would be "unreliable"
    w_rel: float = 0.0
    rel_max_dist: float = 3.0
    rel_max_rotation: float = 30.0
    rel_max_scale: float = 1.5
    # keypoint placement (beyond the paper): the student's soft-argmax in the windows of the
    # teacher's top desc_keypoints NMS maxima should land on the teacher's sub-pixel keypoints
    w_kp: float = 0.0
    # window distributions (beyond the paper): in the same windows, KL from the teacher's DKD
    # weights softmax(t / T) to the student's softmax(s / T), T = DKD's temperature, so that
    # the whole local shape of the map (what DKD reads) follows the teacher, not only its mean
    w_kp_kl: float = 0.0
    # diagnostic: train with the two bf16 defects of the shipped weights' stages 1-3 on purpose
    # (bf16 score-head sigmoid, bf16 deformable sampling positions; ``emulate_bf16_defects``)
    emulate_bf16_defects: bool = False
    # feature hint (beyond the paper): 1 - cos(A Fn_student, Fn_teacher) per pixel, A a 1x1 adapter
    w_feat: float = 0.0
    feat_teacher: str | None = None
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
    # (every run up to cpu_v9_kp_scale.json; a checkpoint without this key was trained so)
    crop_aspect: str = "output"
    # "uniform": every training image equally often; "long_lines": images drawn in proportion to
    # their long LSD segments (man-made structure; ``long_line_weights``, clipped to 0.25-4x the median)
    image_weighting: str = "uniform"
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
    # how batch k is drawn: "stream": from one generator advanced by every batch (every run up to
    # cpu_v61); "per_step": from its own generator (seed, k), so that the batches are the same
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
        rel = lambda p: str(p if Path(p).is_absolute() else (base / p).resolve())  # noqa: E731
        conf.images = [rel(p) for p in conf.images]
        conf.desc_teacher = rel(conf.desc_teacher)
        conf.heat_teachers = [rel(p) for p in conf.heat_teachers]
        conf.df_cache, conf.out = rel(conf.df_cache), rel(conf.out)
        conf.init = None if conf.init is None else rel(conf.init)
        conf.feat_teacher = None if conf.feat_teacher is None else rel(conf.feat_teacher)
        return conf

    @classmethod
    def from_dict(cls, raw: dict) -> TrainConfig:
        return config_from_dict(cls, raw, "training")

    def check(self) -> None:
        """Refuse option values the trainer cannot use (without loading any data)."""
        check_types(self)
        _check_trainable(self.trainable)
        _device(self.device, check_available=False)  # a misspelt device fails before the data
        check_range(self.steps, "steps", 1)
        check_range(self.batch_size, "batch_size", 1)
        if _wants_pairs(self) and self.batch_size % 2:
            raise ValueError(
                f"batch_size {self.batch_size} must be even: the losses on warp pairs (w_desc_nce, w_reproj, "
                "w_rel, w_desc_match, desc_cross_target) train on pairs of crops; use e.g. "
                f"{self.batch_size + 1}."
            )
        if self.crop < MIN_CROP:
            raise ValueError(
                f"crop must be >= {MIN_CROP} px (the encoder downsamples {MIN_CROP}x: a smaller crop is "
                f"mostly padding at its coarsest level), got {self.crop}: use e.g. 256."
            )
        check_choice(self.crop_aspect, ("output", "source"), "crop_aspect")
        check_choice(self.desc_loss, ("l1", "cos"), "desc_loss")
        check_choice(self.image_weighting, ("uniform", "long_lines"), "image_weighting")
        check_range(self.w_rel, "w_rel", 0.0)
        check_range(self.rel_max_dist, "rel_max_dist", 0.0)
        check_range(self.rel_max_rotation, "rel_max_rotation", 0.0, 180.0)
        check_range(self.rel_max_scale, "rel_max_scale", 1.0)  # a ratio and its inverse
        check_range(self.w_df_keep, "w_df_keep", 0.0)
        check_range(self.desc_nce_ignore, "desc_nce_ignore", 0.0)
        check_range(self.w_desc_match, "w_desc_match", 0.0)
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
        if self.desc_match_temperature <= 0:
            raise ValueError(
                f"desc_match_temperature must be > 0, got {self.desc_match_temperature}: use e.g. 0.05."
            )
        if self.w_df_keep > 0 and self.init is None:
            raise ValueError(
                "w_df_keep > 0 needs 'init' (the checkpoint whose distance field is kept) in the config."
            )
        if self.w_feat > 0 and self.feat_teacher is None:
            raise ValueError("w_feat > 0 needs 'feat_teacher' (an ALIKED/UPAL checkpoint) in the config.")


# time_budget_min: steps [a, b) of a run's first session are timed (a: past the first steps'
# one-off costs and the batches the loader processes built before them), and the number of
# steps is fixed at step b
BUDGET_PROBE = (50, 100)
# the share of the budget given to training steps (the rest: held-out checks, checkpoints)
BUDGET_SHARE = 0.92


# the smallest training crop: the encoder's coarsest level is 1/32 of the crop
MIN_CROP = 32


def _device(name: str, check_available: bool = True) -> torch.device:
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


def _check_max_minutes(max_minutes: float | None) -> None:
    if max_minutes is not None and not max_minutes >= 0:  # (NaN too)
        raise ValueError(
            f"max_minutes (--max-minutes) must be >= 0, got {max_minutes}: give the minutes after which "
            "training stops and checkpoints, or leave it out for no limit."
        )


def _wants_pairs(conf: TrainConfig) -> bool:
    """Whether the losses need batches of warp pairs (crops 2k and 2k+1 of one image)."""
    cross = conf.desc_cross_target and (conf.w_desc > 0 or conf.w_desc_match > 0)
    return conf.w_desc_nce > 0 or conf.w_reproj > 0 or conf.w_rel > 0 or conf.w_desc_match > 0 or cross


def _autocast(device: torch.device, precision: str):
    if precision == "fp32":
        return contextlib.nullcontext()
    if device.type == "cpu":
        from ..extractor import cpu_has_native_bf16

        if precision == "auto" and not cpu_has_native_bf16():
            return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def lr_at(step: int, conf: TrainConfig) -> float:
    if step < conf.warmup:
        return conf.lr * (step + 1) / conf.warmup
    t = min((step - conf.warmup) / max(conf.steps - conf.warmup, 1), 1.0)
    return conf.lr_min + 0.5 * (conf.lr - conf.lr_min) * (1 + math.cos(math.pi * t))


def weighted_bce(pred: torch.Tensor, target: torch.Tensor, lam: float, eps: float = 1e-6) -> torch.Tensor:
    return (-lam * target * torch.log(pred + eps) - (1 - target) * torch.log(1 - pred + eps)).mean()


def descriptor_loss(d: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """N x 128 student descriptors against the teacher's: "l1" summed over the dims, "cos"
    1 - cosine similarity; mean over the points."""
    if kind == "cos":
        return (1 - F.cosine_similarity(d, target, dim=1)).mean()
    return (d - target).abs().sum(1).mean()


def df_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, df_min: float) -> torch.Tensor:
    mask = valid & (gt < DF_RADIUS)
    if not mask.any():
        return pred.sum() * 0
    pn = -torch.log(pred / DF_RADIUS + 1e-6)
    gn = -torch.log(gt.clamp(min=df_min) / DF_RADIUS + 1e-6)
    return (pn - gn).abs()[mask].mean()


def df_keep_loss(pred: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
    """Mean L1 over all pixels between -log(D / r) of the prediction and of a reference
    distance field (the same normalisation as :func:`df_loss`, 0 where both say "no line")."""
    pn = -torch.log(pred / DF_RADIUS + 1e-6)
    kn = -torch.log(kept / DF_RADIUS + 1e-6)
    return (pn - kn).abs().mean()


def warp_torch(H: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    p = torch.cat([pts, torch.ones_like(pts[:, :1])], 1) @ H.T
    return p[:, :2] / p[:, 2:3]


def inside_crop(pts: torch.Tensor, size: int, margin: float = 0) -> torch.Tensor:
    """Mask of the points (N x 2) at least ``margin`` px inside a ``size`` px square crop."""
    return ((pts >= margin) & (pts <= size - 1 - margin)).all(1)


def window_kl(teacher: torch.Tensor, student: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """Mean over windows (N x K map values) of KL(softmax(teacher / T) || softmax(student / T)):
    DKD's soft-argmax weights of the student should be the teacher's (0 when the two maps
    differ by a constant in each window). Also the rows of :func:`match_distill_loss`."""
    logp = torch.log_softmax(teacher.float() / temperature, dim=1)
    logq = torch.log_softmax(student.float() / temperature, dim=1)
    return (logp.exp() * (logp - logq)).sum(1).mean()


def info_nce(a: torch.Tensor, b: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE: row i of a (N x D) should match row i of b and no other."""
    logits = a @ b.T / temperature
    target = torch.arange(len(a), device=a.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def info_nce_detected(
    a: torch.Tensor,
    b: torch.Tensor,
    c: torch.Tensor,
    proj: torch.Tensor,
    kc: torch.Tensor,
    temperature: float,
    ignore: float,
) -> torch.Tensor:
    """InfoNCE with the other view's detected keypoints as extra negatives.

    a (N x D): descriptors at keypoints of one view; b (N x D): at their GT projections in the
    other; c (M x D): at the other view's detected keypoints kc (M x 2), proj (N x 2) the GT
    projections. Row i of a should pick b[i] among all of b and those rows of c farther than
    ``ignore`` px from proj[i]; b's side is the symmetric term of :func:`info_nce`.
    """
    pos = a @ b.T / temperature  # N x N
    det = a @ c.T / temperature  # N x M
    near = torch.cdist(proj.float(), kc.float()) < ignore
    det = det.masked_fill(near, float("-inf"))
    target = torch.arange(len(a), device=a.device)
    la = F.cross_entropy(torch.cat([pos, det], dim=1), target)
    lb = F.cross_entropy(pos.T, target)
    return 0.5 * (la + lb)


def match_distill_loss(
    s0: torch.Tensor, s1: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor, temperature: float
) -> torch.Tensor:
    """KL(teacher || student) of the matching distributions between two views' keypoints.

    s0 (N x D), s1 (M x D): the student's descriptors at the keypoints of view 0 and view 1;
    t0, t1: the teacher's at the same keypoints (all L2-normalised). Each row (a keypoint of
    view 0 over the keypoints of view 1) and each column is a softmax of similarity /
    ``temperature``; the mean KL per row and per column, averaged. Zero when the student's
    similarities equal the teacher's; gradients reach s0 and s1 only.
    """
    ss, st = s0 @ s1.T, (t0 @ t1.T).detach()
    return 0.5 * (window_kl(st, ss, temperature) + window_kl(st.T, ss.T, temperature))


def reprojection_loss(
    k0: torch.Tensor, k1: torch.Tensor, H: torch.Tensor, max_dist: float
) -> torch.Tensor | None:
    """Mean distance (px) between mutually nearest keypoints of two warps after mapping
    each set into the other with H (crop 0 -> crop 1) and H^-1, over pairs closer than
    ``max_dist``; gradients flow into both soft-argmax positions. None when no pair is
    close enough."""
    if len(k0) == 0 or len(k1) == 0:
        return None
    p01 = warp_torch(H, k0)
    p10 = warp_torch(torch.linalg.inv(H), k1)
    d = torch.cdist(p01.detach(), k1.detach())
    nn01, nn10 = d.argmin(1), d.argmin(0)
    i = torch.arange(len(k0), device=k0.device)
    mutual = (nn10[nn01] == i) & (d[i, nn01] < max_dist)
    if not mutual.any():
        return None
    i, j = i[mutual], nn01[mutual]
    e01 = (p01[i] - k1[j]).norm(dim=1)
    e10 = (p10[j] - k0[i]).norm(dim=1)
    return 0.5 * (e01.mean() + e10.mean())


def reliability_targets(
    k0: torch.Tensor,
    d0: torch.Tensor,
    k1: torch.Tensor,
    d1: torch.Tensor,
    H: torch.Tensor,
    size: int,
    max_dist: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """For each keypoint of warp 0 (k0 N x 2, descriptors d0 N x D, L2-normalised): 1.0
    when the nearest neighbour of its descriptor among warp 1's (k1, d1) lies within
    ``max_dist`` px of its projection H k0, else 0.0; and the mask of the keypoints whose
    projection falls inside the other crop (``size`` px square; only they are scored)."""
    proj = warp_torch(H, k0)
    inside = inside_crop(proj, size)
    if len(k1) == 0:
        return torch.zeros(len(k0), device=k0.device), inside
    nn = (d0 @ d1.T).argmax(1)
    ok = (k1[nn] - proj).norm(dim=1) < max_dist
    return ok.float(), inside


def pair_similarity(H: torch.Tensor, size: int) -> tuple[float, float]:
    """Rotation (deg) and scale of the homography H (crop 0 -> crop 1) at the centre of a
    ``size`` px crop: how an 8 px step along x there is mapped."""
    c = size / 2
    p = warp_torch(H, H.new_tensor([[c, c], [c + 8.0, c]]))
    v = p[1] - p[0]
    return math.degrees(math.atan2(float(v[1]), float(v[0]))), float(v.norm()) / 8.0


def _load_teacher(path: str, device: torch.device) -> UPAL:
    net, _, _ = load_network(path)
    net = net.to(device).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net


def _save(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


# options a checkpoint may lack, with what the runs before the option existed did
_BEFORE_OPTION = {"crop_aspect": "source"}


def _check_trainable(names) -> None:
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


class Trainer:
    def __init__(self, conf: TrainConfig):
        from .data import TrainSet, find_images, long_line_weights
        from .pseudo_gt import PseudoGTConfig, cache_identities, load_fields, load_training_image

        self.conf = conf
        conf.check()  # before the pseudo-GT and teachers: a bad config fails at once
        if conf.threads:
            torch.set_num_threads(conf.threads)
        self.device = _device(conf.device)
        self.out = Path(conf.out)
        self.out.mkdir(parents=True, exist_ok=True)
        paths = find_images(conf.images, exclude=conf.exclude)
        pconf = PseudoGTConfig(num_warps=conf.df_warps, max_side=conf.df_max_side, seed=conf.df_seed)
        fields_ = load_fields(paths, conf.df_cache, pconf, workers=conf.df_workers or None)
        imgs = {n: load_training_image(p, conf.df_max_side) for n, p in paths.items()}
        hold = {n for n in imgs if any(h in n for h in conf.holdout)}
        if not hold or len(hold) == len(imgs):
            raise ValueError(
                f"holdout {conf.holdout} must select some but not all of the {len(imgs)} images."
            )
        train_imgs = {n: v for n, v in imgs.items() if n not in hold}
        weights = long_line_weights(train_imgs) if conf.image_weighting == "long_lines" else None
        self.train_set = TrainSet(train_imgs, fields_, weights)
        self.holdout = TrainSet({n: v for n, v in imgs.items() if n in hold}, fields_)
        self.params = HomographyParams(
            conf.patch_ratio,
            conf.scale_std,
            conf.max_rotation,
            conf.perspective,
            scale_range=None if conf.scale_range is None else tuple(conf.scale_range),
            full_rotation_prob=conf.full_rotation_prob,
            aspect=conf.crop_aspect,
        )
        # the trainer's held-out check keeps the mild warps of the first runs (comparable curves)
        self.eval_params = HomographyParams(
            conf.patch_ratio, conf.scale_std, conf.max_rotation, conf.perspective, aspect="source"
        )

        loaded: dict[Path, UPAL] = {}  # a checkpoint named in several roles is loaded once

        def teacher(path: str) -> UPAL:
            if Path(path) not in loaded:
                loaded[Path(path)] = _load_teacher(path, self.device)
            return loaded[Path(path)]

        self.desc_teacher = teacher(conf.desc_teacher)
        self.heat_teachers = [teacher(p) for p in conf.heat_teachers]
        self.feat_teacher = teacher(conf.feat_teacher) if conf.w_feat > 0 else None
        self.df_keeper = None
        if conf.w_df_keep > 0:
            if not Path(conf.init).is_file():
                raise FileNotFoundError(f"init checkpoint not found: {conf.init}. Fix 'init' in the config.")
            self.df_keeper = teacher(conf.init)
            if not self.df_keeper.has_distance_field:
                raise ValueError(
                    f"w_df_keep > 0 needs an init checkpoint with a distance field; {conf.init} has none."
                )
        torch.manual_seed(conf.seed)
        self.net = UPAL().to(self.device)
        if conf.emulate_bf16_defects:
            emulate_bf16_defects(self.net)
        # the feature hint's adapter (trained with the student, not part of the model)
        self.adapter = None
        if conf.w_feat > 0:
            self.adapter = torch.nn.Conv2d(128, 128, 1, bias=False).to(self.device)
            torch.nn.init.eye_(self.adapter.weight.data[:, :, 0, 0])
        self.frozen = [
            m for n, m in self.net.named_children() if conf.trainable is not None and n not in conf.trainable
        ]
        for m in self.frozen:
            m.requires_grad_(False)
        params = [p for p in self.net.parameters() if p.requires_grad]
        if self.adapter is not None:
            params += list(self.adapter.parameters())
        self.opt = torch.optim.Adam(params, lr=conf.lr, weight_decay=conf.weight_decay)
        self.step = 0
        self.rng = np.random.default_rng(conf.seed)
        # what a resumed run must share with the run it continues (content, not names)
        self.inputs = {
            "init_sha256": sha256(Path(conf.init)) if conf.init and Path(conf.init).is_file() else None,
            "desc_teacher_sha256": sha256(Path(conf.desc_teacher)),
            "heat_teachers_sha256": [sha256(Path(p)) for p in conf.heat_teachers],
            **({"feat_teacher_sha256": sha256(Path(conf.feat_teacher))} if conf.w_feat > 0 else {}),
            "images": digest(cache_identities(paths, pconf)),
        }
        self.ema: dict[str, torch.Tensor] | None = None
        self.budget_steps: int | None = None  # the number of steps time_budget_min fixed
        self._resume()
        if conf.ema_decay > 0 and self.ema is None:
            self.ema = {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    # ---- weight average -------------------------------------------------------------
    @torch.no_grad()
    def _update_ema(self) -> None:
        d = self.conf.ema_decay
        if self.conf.init is None:  # from random weights: do not keep the initialisation for long
            d = min(d, (1 + self.step) / (10 + self.step))
        for k, v in self.net.state_dict().items():
            if v.is_floating_point():
                self.ema[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:  # e.g. BatchNorm's num_batches_tracked
                self.ema[k].copy_(v)

    @contextlib.contextmanager
    def _ema_weights(self):
        """The network holds the averaged weights inside the block, its own ones after it."""
        own = {k: v.clone() for k, v in self.net.state_dict().items()}
        self.net.load_state_dict(self.ema)
        try:
            yield
        finally:
            self.net.load_state_dict(own)

    # ---- checkpoints ----------------------------------------------------------------
    def _state(self) -> dict:
        return {
            "plloc_checkpoint": CHECKPOINT_VERSION,
            "model": self.net.state_dict(),
            "config": {"train": asdict(self.conf), "step": self.step, "inputs": self.inputs},
            "train_state": {
                "optimizer": self.opt.state_dict(),
                "step": self.step,
                "rng": json.dumps(self.rng.bit_generator.state),
                "torch_rng": torch.get_rng_state(),
                **({"adapter": self.adapter.state_dict()} if self.adapter is not None else {}),
                **({"ema": self.ema} if self.ema is not None else {}),
                **({"budget_steps": self.budget_steps} if self.budget_steps is not None else {}),
            },
        }

    def _resume(self) -> None:
        last = self.out / "last.pt"
        if not last.is_file():
            if self.conf.init is not None:
                if not Path(self.conf.init).is_file():
                    raise FileNotFoundError(
                        f"init checkpoint not found: {self.conf.init}. Fix 'init' in the config."
                    )
                init = torch.load(self.conf.init, map_location="cpu", weights_only=True)
                self.net.load_state_dict(init["model"])
                tqdm.write(f"Initialised the model from {self.conf.init}.")
            return
        ckpt = torch.load(last, map_location="cpu", weights_only=True)
        self._check_resume(last, ckpt.get("config", {}))
        self.net.load_state_dict(ckpt["model"])
        st = ckpt["train_state"]
        if self.adapter is not None and "adapter" in st:
            self.adapter.load_state_dict(st["adapter"])
        if self.conf.ema_decay > 0:  # _check_resume refused a run started with another ema_decay
            self.ema = {k: v.to(self.device) for k, v in st["ema"].items()}
        self.opt.load_state_dict(st["optimizer"])
        self.step = int(st["step"])
        if "budget_steps" in st:
            self.budget_steps = int(st["budget_steps"])
            if self.conf.steps > self.budget_steps:
                tqdm.write(f"{last}: time_budget_min fixed this run at {self.budget_steps} steps.")
            self.conf.steps = min(self.conf.steps, self.budget_steps)
        self.rng.bit_generator.state = json.loads(st["rng"])
        torch.set_rng_state(st["torch_rng"])
        tqdm.write(f"Resumed from {last} at step {self.step}.")

    def _check_resume(self, last: Path, stored: dict) -> None:
        """Refuse to continue a run that was started with other options or inputs."""
        free = {"steps", "device", "threads", "eval_every", "ckpt_every", "keep_every", "out", "precision"}
        free |= {"loader_workers", "df_workers", "time_budget_min"}  # how fast, not what is trained
        old_inputs = stored.get("inputs")
        if old_inputs is not None:  # where the inputs lie is free: their contents are compared below
            free |= {"images", "desc_teacher", "heat_teachers", "feat_teacher", "init", "df_cache"}
        defaults = {**asdict(TrainConfig()), **_BEFORE_OPTION}
        old, new = stored.get("train", {}), asdict(self.conf)
        diff = sorted(k for k in new if k not in free and old.get(k, defaults.get(k)) != new[k])
        if old_inputs is None:
            tqdm.write(f"{last} records no input identity (an older plloc); resuming on the config alone.")
        else:
            diff += sorted(k for k, v in self.inputs.items() if old_inputs.get(k) != v)
        if diff:
            hint = "".join(
                f' (a run started before {k} existed: add "{k}": {json.dumps(v)} to continue it)'
                for k, v in _BEFORE_OPTION.items()
                if k in diff and k not in old
            )
            raise ValueError(
                f"{last} belongs to a run started with other options or inputs "
                f"(differs in {', '.join(diff)}){hint}; choose another --out, or delete the run folder to "
                "start over."
            )

    def save(self) -> None:
        _save(self.out / "last.pt", self._state())

    # ---- one step ---------------------------------------------------------------------
    def _to_device(self, batch: dict) -> dict:
        b = {k: v.to(self.device) for k, v in batch.items()}
        if self.device.type == "cpu":
            b["image"] = b["image"].contiguous(memory_format=torch.channels_last)
        return b

    @torch.no_grad()
    def _teacher_targets(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Heatmap target, the descriptor teacher's Fn and the feature teacher's Fn (None
        where no loss needs them)."""
        outs: dict[UPAL, object] = {}  # one forward per teacher, whatever its roles

        def dense(t: UPAL):
            if t not in outs:
                outs[t] = t.forward_dense(image)
            return outs[t]

        with _autocast(self.device, self.conf.precision):
            heats = [dense(t).heatmap.float() for t in self.heat_teachers]
            fn = dense(self.desc_teacher).features if self._wants_teacher_descs() else None
            hint = dense(self.feat_teacher).features if self.feat_teacher is not None else None
        return torch.stack(heats).amax(0), fn, hint

    def _wants_pairs(self) -> bool:
        return _wants_pairs(self.conf)

    def _wants_teacher_descs(self) -> bool:
        return self.conf.w_desc > 0 or self.conf.w_desc_match > 0

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        conf = self.conf
        image = batch["image"]
        target, tfn, hint = self._teacher_targets(image)
        with _autocast(self.device, conf.precision):
            out = self.net.forward_dense(image)
            descs, tdescs, keypoints, soft, cells, rel_descs = [], [], [], [], [], []
            for b in range(image.shape[0]):
                if conf.w_reproj > 0:  # soft-argmax positions keep their gradient
                    kp_soft, _, _ = dkd(out.heatmap[b].float(), conf.desc_keypoints, conf.nms_radius)
                    soft.append(kp_soft)
                    kpts = kp_soft.detach()
                else:
                    kpts, _, _ = dkd(out.heatmap[b].detach(), conf.desc_keypoints, conf.nms_radius)
                keypoints.append(kpts.detach().float())
                if self._wants_teacher_descs() or conf.w_desc_nce > 0:
                    descs.append(self.net.descriptor_branch(out.features[b], kpts))
                if conf.w_rel > 0:  # what the reliability term needs: NMS cells and descriptors
                    cells.append(nms_cells(out.heatmap[b].detach(), conf.desc_keypoints, conf.nms_radius))
                    if descs:  # the descriptor terms' own, detached
                        rel_descs.append(descs[b].detach().float())
                    else:
                        with torch.no_grad():
                            rel_descs.append(self.net.descriptor_branch(out.features[b], kpts).float())
                if self._wants_teacher_descs():
                    with torch.no_grad():
                        tdescs.append(self.desc_teacher.descriptor_branch(tfn[b], kpts))
        if conf.desc_cross_target and tdescs and "H" in batch:
            tdescs = self._cross_view_targets(batch, tfn, keypoints, tdescs)
        heat = weighted_bce(out.heatmap.float(), target, conf.lambda_bce)
        keep = None
        if self.df_keeper is not None:
            with torch.no_grad(), _autocast(self.device, conf.precision):
                kept = self.df_keeper.forward_dense(image).distance_field.float()
            keep = df_keep_loss(out.distance_field.float(), kept)
        dfl = df_loss(out.distance_field.float(), batch["df"], batch["df_valid"], conf.df_min)
        if tdescs:
            d, td = torch.cat(descs).float(), torch.cat(tdescs).float()
            desc = descriptor_loss(d, td, conf.desc_loss) if len(d) else heat * 0
        else:
            desc = heat.detach() * 0
        total = conf.w_heat * heat + conf.w_df * dfl + conf.w_desc * desc
        out_losses = {"total": total, "heat": heat, "df": dfl, "desc": desc}
        if keep is not None:
            out_losses["total"] = out_losses["total"] + conf.w_df_keep * keep
            out_losses["df_keep"] = keep
        if conf.w_kp > 0 or conf.w_kp_kl > 0:
            terms, kls = [], []
            for b in range(image.shape[0]):
                t = target[b]
                rows, cols = nms_cells(t, conf.desc_keypoints, conf.nms_radius)
                if len(rows):
                    s_map = out.heatmap[b].float()
                    kt, _ = soft_argmax_at(t, rows, cols, conf.nms_radius)
                    ks, _ = soft_argmax_at(s_map, rows, cols, conf.nms_radius)
                    terms.append(((ks - kt) ** 2).sum(1).add(1e-8).sqrt().mean())
                    if conf.w_kp_kl > 0:
                        r = conf.nms_radius
                        win_t, win_s = window_patches(t, rows, cols, r), window_patches(s_map, rows, cols, r)
                        kls.append(window_kl(win_t, win_s))
            if terms:
                kp = torch.stack(terms).mean()
                out_losses["total"] = out_losses["total"] + conf.w_kp * kp
                out_losses["kp"] = kp
            if kls:
                kl = torch.stack(kls).mean()
                out_losses["total"] = out_losses["total"] + conf.w_kp_kl * kl
                out_losses["kp_kl"] = kl
        if hint is not None:
            feat = 1 - F.cosine_similarity(self.adapter(out.features.float()), hint.float(), dim=1).mean()
            out_losses["total"] = out_losses["total"] + conf.w_feat * feat
            out_losses["feat"] = feat
        if conf.w_desc_nce > 0 and "H" in batch:
            nce = []
            for k in range(0, image.shape[0] - 1, 2):
                kp = keypoints[k]
                proj = warp_torch(batch["H"][k // 2].to(kp), kp)
                inside = inside_crop(proj, image.shape[-1], conf.nms_radius)
                if inside.sum() < 2:
                    continue
                with _autocast(self.device, conf.precision):
                    db = self.net.descriptor_branch(out.features[k + 1], proj[inside])
                if conf.desc_nce_detected:
                    nce.append(
                        info_nce_detected(
                            descs[k][inside].float(),
                            db.float(),
                            descs[k + 1].float(),
                            proj[inside],
                            keypoints[k + 1],
                            conf.desc_nce_temperature,
                            conf.desc_nce_ignore,
                        )
                    )
                else:
                    nce.append(info_nce(descs[k][inside].float(), db.float(), conf.desc_nce_temperature))
            if nce:
                n = torch.stack(nce).mean()
                out_losses["total"] = out_losses["total"] + conf.w_desc_nce * n
                out_losses["desc_nce"] = n
        if conf.w_desc_match > 0 and "H" in batch:
            terms = []
            for k in range(0, image.shape[0] - 1, 2):
                if len(descs[k]) and len(descs[k + 1]):
                    terms.append(
                        match_distill_loss(
                            descs[k].float(),
                            descs[k + 1].float(),
                            tdescs[k].float(),
                            tdescs[k + 1].float(),
                            conf.desc_match_temperature,
                        )
                    )
            if terms:
                m = torch.stack(terms).mean()
                out_losses["total"] = out_losses["total"] + conf.w_desc_match * m
                out_losses["desc_match"] = m
        if conf.w_reproj > 0 and "H" in batch:
            terms = []
            for k in range(0, image.shape[0] - 1, 2):
                H = batch["H"][k // 2].to(torch.float32)
                r = reprojection_loss(soft[k], soft[k + 1], H, conf.reproj_max_dist)
                if r is not None:
                    terms.append(r)
            if terms:
                rp = torch.stack(terms).mean()
                out_losses["total"] = out_losses["total"] + conf.w_reproj * rp
                out_losses["reproj"] = rp
        if conf.w_rel > 0 and "H" in batch:
            scores, targets = [], []
            for k in range(0, image.shape[0] - 1, 2):
                H = batch["H"][k // 2].to(torch.float32)
                angle, scale = pair_similarity(H, image.shape[-1])
                s_max = conf.rel_max_scale
                if abs(angle) > conf.rel_max_rotation or not 1 / s_max <= scale <= s_max:
                    continue
                for a, b, Hab in ((k, k + 1, H), (k + 1, k, torch.linalg.inv(H))):
                    t, inside = reliability_targets(
                        keypoints[a],
                        rel_descs[a],
                        keypoints[b],
                        rel_descs[b],
                        Hab,
                        image.shape[-1],
                        conf.rel_max_dist,
                    )
                    rows, cols = cells[a]
                    scores.append(out.heatmap[a, 0, rows, cols].float()[inside])
                    targets.append(t[inside])
            s_all = torch.cat(scores) if scores else out.heatmap.new_zeros(0)
            t_all = torch.cat(targets) if targets else s_all
            if len(s_all):
                rel = F.binary_cross_entropy(s_all.clamp(1e-6, 1 - 1e-6), t_all)
                out_losses["total"] = out_losses["total"] + conf.w_rel * rel
                out_losses["rel"] = rel
                out_losses["rel_ok"] = t_all.mean().detach()
        return out_losses

    @torch.no_grad()
    def _cross_view_targets(self, batch: dict, tfn, keypoints: list, tdescs: list) -> list:
        """``desc_cross_target``: each warp's teacher descriptors averaged (then normalised) with
        the teacher's at the keypoints' GT projections in the other warp of its pair, for the
        keypoints whose projection lies inside that crop (the others keep their own)."""
        out = list(tdescs)
        for k in range(0, len(keypoints) - 1, 2):
            H = batch["H"][k // 2].to(torch.float32)
            for a, b, Hab in ((k, k + 1, H), (k + 1, k, torch.linalg.inv(H))):
                if not len(keypoints[a]):
                    continue
                proj = warp_torch(Hab, keypoints[a])
                inside = inside_crop(proj, batch["image"].shape[-1], self.conf.nms_radius)
                if not inside.any():
                    continue
                with _autocast(self.device, self.conf.precision):
                    other = self.desc_teacher.descriptor_branch(tfn[b], proj[inside]).float()
                t = tdescs[a].float().clone()
                t[inside] = F.normalize(t[inside] + other, dim=1)
                out[a] = t
        return out

    @torch.no_grad()
    def fit_adapter(self, batches: list[dict], max_pixels: int = 400_000) -> float:
        """Start the feature hint's adapter at the least-squares map from the student's Fn
        to the teacher's over a few batches (a random 1x1 start would take hundreds of steps
        to mean anything); returns the mean cosine it reaches there."""
        S, T = [], []
        self.net.eval()
        for batch in batches:
            with _autocast(self.device, self.conf.precision):  # as _teacher_targets, the hint teacher only
                hint = self.feat_teacher.forward_dense(batch["image"]).features
                s = self.net.forward_dense(batch["image"]).features
            S.append(s.float().permute(0, 2, 3, 1).reshape(-1, s.shape[1]))
            T.append(hint.float().permute(0, 2, 3, 1).reshape(-1, hint.shape[1]))
        self._train_mode()
        S, T = torch.cat(S), torch.cat(T)
        pick = torch.randperm(len(S), generator=torch.Generator().manual_seed(0))[:max_pixels].to(S.device)
        S, T = S[pick], T[pick]
        A = torch.linalg.lstsq(S.double(), T.double()).solution.T.float()  # T ~ S A^T
        self.adapter.weight.data.copy_(A[:, :, None, None])
        return float(F.cosine_similarity(S @ A.T, T, dim=1).mean())

    def _train_mode(self) -> None:
        """Training mode, but frozen modules keep their BatchNorm statistics (eval mode)."""
        self.net.train()
        for m in self.frozen:
            m.eval()

    # ---- evaluation -------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self, num_keypoints: int = 512) -> dict[str, float]:
        """Held-out images: MMA@3px of student MNN matches on a fixed synthetic warp, DF L1."""
        from .data import warp_sample

        self.net.eval()
        rng = np.random.default_rng(1234)
        mma, dfs = [], []
        for name in self.holdout.names:
            img, df = self.holdout.images[name], self.holdout.fields[name].astype(np.float32)
            x0, df0, v0, H = warp_sample(img, df, rng, self.conf.crop, self.eval_params, augment=False)
            x1, _, _, H1 = warp_sample(img, df, rng, self.conf.crop, self.eval_params, augment=False)
            H01 = H1 @ np.linalg.inv(H)
            ims = torch.from_numpy(np.stack([x0, x1])).permute(0, 3, 1, 2).to(self.device)
            with _autocast(self.device, self.conf.precision):
                out = self.net.forward_dense(ims)
                kd = []
                for b in range(2):
                    k, _, _ = dkd(out.heatmap[b].float(), num_keypoints, self.conf.nms_radius)
                    kd.append((k.float(), self.net.descriptor_branch(out.features[b], k)))
            (k0, d0), (k1, d1) = kd
            if len(k0) and len(k1):
                m, _ = match_points(d0, d1)
                err = point_errors(k0.cpu().numpy(), k1.cpu().numpy(), m, H01)
                mma.append(float((err < 3).mean()) if len(err) else 0.0)
            dfs.append(
                float(
                    df_loss(
                        out.distance_field[:1].float(),
                        torch.from_numpy(df0)[None, None].to(self.device),
                        torch.from_numpy(v0)[None, None].to(self.device),
                        self.conf.df_min,
                    )
                )
            )
        self._train_mode()
        return {"mma3": float(np.mean(mma)) if mma else 0.0, "df_l1": float(np.mean(dfs))}

    # ---- loop ---------------------------------------------------------------------------
    def train(self, max_minutes: float | None = None) -> Path:
        # (no range check here: a caller whose deadline has passed gives <= 0, one step then)
        conf = self.conf
        self._train_mode()
        if self.device.type == "cpu":
            self.net = self.net.to(memory_format=torch.channels_last)
        log_path, eval_path = self.out / "log.csv", self.out / "eval.csv"
        t_start = time.time()
        if conf.w_feat > 0 and self.step == 0:
            rng = np.random.default_rng(conf.seed + 1)
            bs = [self.train_set.batch(rng, conf.batch_size, conf.crop, self.params) for _ in range(4)]
            cos = self.fit_adapter([self._to_device(b) for b in bs])
            tqdm.write(f"Feature hint: the least-squares adapter reaches cosine {cos:.3f} to the teacher's.")
        first, t_probe = self.step, None
        timed = conf.time_budget_min > 0 and self.budget_steps is None
        if timed and conf.warmup < first + BUDGET_PROBE[1] <= conf.steps:
            raise ValueError(
                f"time_budget_min: this run is at step {first}, past the steps of its warm-up "
                f"({conf.warmup}) in which the budget times it (a run stopped before its steps were fixed, "
                "or a budget added on resume); resume it with time_budget_min 0 and the steps you want."
            )
        bar = tqdm(total=conf.steps, initial=self.step, desc="train", unit="step")
        batches = self._batches()
        try:
            while self.step < conf.steps:
                for g in self.opt.param_groups:
                    g["lr"] = lr_at(self.step, conf)
                if self.step - first == BUDGET_PROBE[0]:
                    t_probe = time.time()
                batch = self._to_device(next(batches))
                t0 = time.time()
                loss = self.losses(batch)
                self.opt.zero_grad(set_to_none=True)
                loss["total"].backward()
                torch.nn.utils.clip_grad_norm_(self.net.parameters(), 10.0)
                self.opt.step()
                self.step += 1
                if self.ema is not None:
                    self._update_ema()
                vals = {k: v.item() for k, v in loss.items()}
                _append_csv(
                    log_path,
                    {
                        "step": self.step,
                        "lr": lr_at(self.step - 1, conf),
                        **vals,
                        "sec": round(time.time() - t0, 3),
                    },
                )
                bar.set_postfix({k: f"{v:.3f}" for k, v in vals.items()})
                bar.update()
                if timed and self.step - first == BUDGET_PROBE[1]:
                    per_step = (time.time() - t_probe) / (BUDGET_PROBE[1] - BUDGET_PROBE[0])
                    self._fix_budget_steps(per_step, t_start)
                    timed = False
                    bar.total = conf.steps
                    bar.refresh()
                if self.step % conf.ckpt_every == 0 or self.step == conf.steps:
                    self.save()
                if conf.keep_every and (self.step % conf.keep_every == 0 or self.step == conf.steps):
                    self.keep()
                if self.step % conf.eval_every == 0 or self.step == conf.steps:
                    ev = self.evaluate()
                    if self.ema is not None:
                        with self._ema_weights():
                            ev["mma3_ema"] = self.evaluate()["mma3"]
                    wall = round((time.time() - t_start) / 60, 2)
                    _append_csv(eval_path, {"step": self.step, **ev, "wall_min": wall})
                    mma, dfl = ev["mma3"], ev["df_l1"]
                    tqdm.write(f"step {self.step}: held-out MMA@3px {mma:.3f}, DF L1 {dfl:.3f}")
                if max_minutes is not None and time.time() - t_start > 60 * max_minutes:
                    self.save()
                    tqdm.write(f"Stopped after {max_minutes} min at step {self.step}; rerun to resume.")
                    break
        finally:
            batches.close()  # stops the loader processes, also when a step raised
            bar.close()
        self.save()
        return self.out / "last.pt"

    def keep(self) -> list[Path]:
        """Keep the current weights (and their average, with ``ema_decay``) as
        ``step_XXXXXX.pt`` (``step_XXXXXX_ema.pt``), loadable like any checkpoint."""
        kept = {"": self.net.state_dict(), **({"_ema": self.ema} if self.ema is not None else {})}
        paths = []
        for suffix, sd in kept.items():
            paths.append(self.out / f"step_{self.step:06d}{suffix}.pt")
            _save(
                paths[-1],
                {
                    "plloc_checkpoint": CHECKPOINT_VERSION,
                    "model": sd,
                    "config": {
                        "train": asdict(self.conf),
                        "step": self.step,
                        "weights": "average" if suffix else "trained",
                    },
                },
            )
        return paths

    def _batches(self):
        """The training batches from the current step on (``batch_seeding``, ``loader_workers``)."""
        conf = self.conf
        args = (conf.batch_size, conf.crop, self.params)
        if conf.batch_seeding == "stream":
            while True:
                yield self.train_set.batch(self.rng, *args, pairs=self._wants_pairs())
        from .data import StepBatches, step_batches

        dataset = StepBatches(self.train_set, conf.seed, *args, pairs=self._wants_pairs())
        yield from step_batches(dataset, self.step, conf.loader_workers)

    def _fix_budget_steps(self, sec_per_step: float, t_start: float) -> None:
        """``time_budget_min``: the number of steps that ends the run within its budget, kept in
        last.pt (the lr schedule, cosine to ``steps``, depends on it)."""
        conf = self.conf
        left = 60 * conf.time_budget_min * BUDGET_SHARE - (time.time() - t_start)
        self.budget_steps = max(self.step + int(left / sec_per_step), self.step + 1)
        conf.steps = min(conf.steps, self.budget_steps)
        if conf.steps <= conf.warmup:
            tqdm.write(
                f"Warning: the time budget buys {conf.steps} steps, no more than the warm-up "
                f"({conf.warmup}): the lr never decays. Give a longer time_budget_min or a shorter warmup."
            )
        tqdm.write(
            f"Time budget {conf.time_budget_min} min: {sec_per_step:.3f} s per step, so {conf.steps} steps "
            f"in all{' (the steps cap)' if conf.steps < self.budget_steps else ''}."
        )
        self.save()


def _append_csv(path: Path, row: dict) -> None:
    """Append ``row`` under the file's header; a key the header lacks (a loss term that a step
    had and the first step did not) extends it, and the rows written so far are rewritten under
    the new header (temp file + rename), so every value stays in its own column."""
    fields = list(row)
    if path.is_file():
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            extra = [k for k in fields if k not in header]
            old_rows = list(reader) if extra else None
        if extra:
            header += extra
            tmp = path.with_suffix(".tmp")
            with open(tmp, "w", newline="") as f:
                # (extrasaction: a row that an older plloc wrote past its header is cut to it)
                w = csv.DictWriter(f, fieldnames=header, restval="", extrasaction="ignore")
                w.writeheader()
                w.writerows(old_rows)
            os.replace(tmp, path)
        fields = header
    new = not path.is_file()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, restval="")
        if new:
            w.writeheader()
        w.writerow(row)


def train(conf: TrainConfig, max_minutes: float | None = None) -> Path:
    _check_max_minutes(max_minutes)  # before the pseudo-GT and teachers are loaded
    return Trainer(conf).train(max_minutes)


def export_weights(checkpoint: str | Path, output: str | Path, note: dict | None = None) -> Path:
    """Write a shippable fp16 plloc checkpoint (model only) and its SHA256SUMS entry."""
    checkpoint, output = Path(checkpoint), Path(output)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"Checkpoint not found: {checkpoint}.")
    if same_path(output, checkpoint):
        raise ValueError(
            f"Output {output} is the checkpoint {checkpoint} itself: exporting over it would drop its "
            "training state (no resume); give another output name, e.g. -o plloc_upal.pt."
        )
    fix = "pass a step_*.pt / last.pt written by plloc train"
    try:
        ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for bad files (as load_network)
        why = f"{type(e).__name__}: {unreadable_checkpoint_reason(checkpoint, e)[:80]}"
        raise ValueError(f"{checkpoint} is not a plloc training checkpoint ({why}); {fix}.") from None
    model = ckpt.get("model") if isinstance(ckpt, dict) else None
    if not isinstance(model, dict) or not all(isinstance(v, torch.Tensor) for v in model.values()):
        raise ValueError(f"{checkpoint} is not a plloc training checkpoint (no 'model' state dict); {fix}.")
    sd = {k: v.half() if v.is_floating_point() else v for k, v in model.items()}
    cfg = dict(ckpt.get("config", {}))
    cfg.update(note or {})
    output.parent.mkdir(parents=True, exist_ok=True)
    _save(output, {"plloc_checkpoint": CHECKPOINT_VERSION, "model": sd, "config": cfg})
    sums = output.parent / "SHA256SUMS"
    lines = [
        ln
        for ln in (sums.read_text().splitlines() if sums.is_file() else [])
        if ln.split("  ", 1)[-1] != output.name  # "<sha256>  <name>": this file's old line only
    ]
    lines.append(f"{sha256(output)}  {output.name}")
    sums.write_text("\n".join(lines) + "\n")
    return output
