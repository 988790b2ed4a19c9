"""Training of the fast model's distance-field head (``--weights fast``).

The fast model is the embedded model's point branch (encoder, score head, SDDH: frozen, so
its keypoints and descriptors are those of the default model) with a new, cheap
distance-field head (``plloc.models.fast.FastDistanceFieldBranch``). The head is distilled
from the teacher's own distance field on whole training images: the encoder's parts of an
image are computed once (the encoder is frozen) and cached with the teacher's field, and
the head learns an L1 fit of the field, weighted up where the teacher's distance is small
(where the fast LSD reads the field: seeds, level lines and validation use D < 1.5 px).

A config is a JSON file with ``"kind": "fast_df"`` and any of ``FastDFConfig``'s fields
(``plloc train CONFIG`` dispatches on the kind). Paths are relative to the file;
``${PLLOC_DATA}`` is the data folder. The checkpoint with the lowest held-out loss is
``best.pt``; ``last.pt`` holds the training state and a rerun resumes from it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import check_range, check_types, config_from_dict
from ..image import read_image, to_float_rgb
from ..io import load_checkpoint
from ..models.fast import DF_RADIUS, WIDTH
from ..models.upal import UPAL, pad_to_stride
from ..models.weights import load_network, sha256
from .config import DATA, resolve_config_path
from .data import find_images

logger = logging.getLogger(__name__)

KIND = "fast_df"


@dataclass(frozen=True)
class FastDFConfig:
    """Options of the fast head's distillation (a JSON file with any subset of these keys)."""

    images: list = field(default_factory=lambda: [f"{DATA}/train"])
    exclude: list = field(default_factory=lambda: ["castle-P30"])  # name substrings left out
    holdout: list = field(default_factory=lambda: ["bsds500/test/1"])  # name substrings: validation
    max_images: int = 400  # training images used (the first ones after a seeded shuffle)
    flip: bool = True  # each image also mirrored left-right (a second, different image)
    windows: int = 2  # training windows per image (and per mirror image)
    window: int = 160  # their side (px)
    teacher: str | None = None  # None: the embedded default weights
    out: str = "runs/fast_df"
    width: int = WIDTH
    steps: int = 3000
    batch_size: int = 4
    lr: float = 3e-3
    lr_min: float = 3e-5
    warmup: int = 100
    near_distance: float = 2.0  # px: the teacher's distances where the loss weighs more
    near_weight: float = 5.0
    eval_every: int = 250
    seed: int = 0
    threads: int = 0  # torch threads (0: leave as it is)

    def __post_init__(self):
        check_types(self)
        check_range(self.max_images, "max_images", 1)
        check_range(self.width, "width", 4, 128)
        check_range(self.windows, "windows", 1, 64)
        check_range(self.window, "window", 16, 4096)
        check_range(self.steps, "steps", 1)
        check_range(self.batch_size, "batch_size", 1, 256)
        check_range(self.lr, "lr", 0.0, 1.0)
        check_range(self.lr_min, "lr_min", 0.0, 1.0)
        check_range(self.warmup, "warmup", 0)
        check_range(self.near_distance, "near_distance", 0.0, DF_RADIUS)
        check_range(self.near_weight, "near_weight", 0.0, 1e3)
        check_range(self.eval_every, "eval_every", 1)
        check_range(self.threads, "threads", 0, 256)
        if self.width != WIDTH:
            raise ValueError(f"width must be {WIDTH} (the inference path's layout), got {self.width}.")

    @classmethod
    def from_dict(cls, options: dict) -> FastDFConfig:
        return config_from_dict(cls, options, "fast_df training")

    @classmethod
    def from_file(cls, path: str | Path, **overrides) -> FastDFConfig:
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"Cannot read training config {path}: {e}") from None
        if not isinstance(raw, dict) or raw.pop("kind", None) != KIND:
            raise ValueError(f'{path} is not a fast_df training config (it needs "kind": "{KIND}").')
        raw.update({k: v for k, v in overrides.items() if v is not None})
        base = path.resolve().parent

        def resolve(p):
            return None if p is None else resolve_config_path(str(p), base)

        for key in ("images",):
            if key in raw and isinstance(raw[key], list):
                raw[key] = [resolve(p) for p in raw[key]]
        for key in ("teacher", "out"):
            if raw.get(key) is not None:
                raw[key] = resolve(raw[key])
        conf = cls.from_dict(raw)
        if "images" not in raw:
            conf = cls.from_dict({**raw, "images": [resolve(p) for p in conf.images]})
        return conf


def is_fast_df_config(path: str | Path) -> bool:
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(raw, dict) and raw.get("kind") == KIND


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class _Sample:
    """One training window of an image: the encoder's concatenated map F there (fp16), the
    teacher's distances, and which pixels the loss may read (see ``build_cache``)."""

    def __init__(self, feats: torch.Tensor, d: torch.Tensor, mask: torch.Tensor, origin: tuple):
        self.origin = origin  # (image index, mirrored, row, column) of the window
        self.feats = feats.half()  # 1 x 128 x S x S
        self.d = d.float()  # 1 x 1 x S x S (px)
        self.mask = mask  # 1 x 1 x S x S bool


MARGIN = 2  # the head's two 3x3 layers: pixels this close to a window edge see its padding


def build_cache(
    teacher: UPAL, paths: list[Path], flip: bool, windows: int, size: int, seed: int, desc: str
) -> list[_Sample]:
    """``windows`` random ``size`` x ``size`` windows of each image (and of its mirror image):
    the encoder's F over the window (computed on the whole image, as at inference) and the
    teacher's field. The fast head's 3x3 layers zero-pad at the window's edges, which only
    matches inference where the edge is the image's border, so the loss leaves out the
    ``MARGIN`` pixels along the other edges: every pixel it reads gets exactly the value the
    head computes on the whole image."""
    fused = teacher.fused().to(memory_format=torch.channels_last)
    rng = np.random.default_rng(seed)
    out = []
    for i, p in enumerate(tqdm(paths, desc=desc, unit="img")):
        rgb = to_float_rgb(read_image(p))[None]
        for mirrored in (False, True) if flip else (False,):
            x = rgb.flip(-1) if mirrored else rgb
            with torch.inference_mode():
                padded, crop, _, _ = pad_to_stride(x.contiguous(memory_format=torch.channels_last))
                fn_full, norm = fused.encoder_backbone.normalized(padded, False)
                fn = fn_full[crop]
                d = DF_RADIUS * torch.exp(-fused.distance_field_branch(fn).float())
                feats = fn.float() * norm[crop]
            _, _, h, w = d.shape
            s = min(size, h, w)
            for _ in range(windows):
                r, c = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
                mask = torch.ones((1, 1, s, s), dtype=torch.bool)
                if r > 0:
                    mask[..., :MARGIN, :] = False
                if r + s < h:
                    mask[..., s - MARGIN :, :] = False
                if c > 0:
                    mask[..., :, :MARGIN] = False
                if c + s < w:
                    mask[..., :, s - MARGIN :] = False
                win = (slice(None), slice(None), slice(r, r + s), slice(c, c + s))
                out.append(_Sample(feats[win].clone(), d[win].clone(), mask, (i, mirrored, r, c)))
    return out


def _loss(head, batch: list[_Sample], conf: FastDFConfig) -> torch.Tensor:
    feats = torch.cat([b.feats for b in batch]).float()
    target = torch.cat([b.d for b in batch])
    mask = torch.cat([b.mask for b in batch]).float()
    y = head.head(head.project_concat(feats))
    d = DF_RADIUS * torch.exp(-y)
    wgt = mask * (1.0 + conf.near_weight * (target < conf.near_distance).float())
    return ((d - target).abs() * wgt).sum() / wgt.sum()


def _lr(conf: FastDFConfig, step: int) -> float:
    if step < conf.warmup:
        return conf.lr * (step + 1) / conf.warmup
    t = (step - conf.warmup) / max(conf.steps - conf.warmup, 1)
    return conf.lr_min + 0.5 * (conf.lr - conf.lr_min) * (1 + math.cos(math.pi * min(t, 1.0)))


def _digest(conf: FastDFConfig, names: list[str], teacher_sha: str) -> str:
    """What the run is a function of (a resume with other inputs is refused)."""
    keep = {k: v for k, v in asdict(conf).items() if k not in ("steps", "eval_every", "threads", "out")}
    return hashlib.sha256(json.dumps([keep, names, teacher_sha], sort_keys=True).encode()).hexdigest()


def fast_network(teacher: UPAL, head_state: dict | None = None) -> UPAL:
    """The fast model: ``teacher``'s point branch and a fast distance-field head."""
    net = UPAL(num_samples=teacher.descriptor_branch.num_samples, with_distance_field=False,
               fast_distance_field=True)  # fmt: skip
    sd = {k: v for k, v in teacher.state_dict().items() if not k.startswith("distance_field_branch.")}
    net.load_state_dict(sd, strict=False)
    if head_state is not None:
        net.fast_distance_field_branch.load_state_dict(head_state)
    return net.eval()


def train_fast_df(conf: FastDFConfig) -> Path:
    """Distil the fast head; returns the path of ``best.pt`` (a plloc checkpoint)."""
    if conf.threads:
        torch.set_num_threads(conf.threads)
    out = Path(conf.out)
    out.mkdir(parents=True, exist_ok=True)
    teacher, _, _ = load_network(conf.teacher)
    teacher_sha = sha256(Path(conf.teacher)) if conf.teacher else "embedded:" + _embedded_sha()
    if teacher.distance_field_branch is None:
        raise ValueError(f"The teacher {conf.teacher} has no distance-field head to distil from.")
    for p in teacher.parameters():
        p.requires_grad_(False)
    imgs = find_images(conf.images, exclude=conf.exclude)
    hold = sorted(n for n in imgs if any(h in n for h in conf.holdout))
    train_names = sorted(n for n in imgs if n not in set(hold))
    if not hold or not train_names:
        raise ValueError(f"holdout {conf.holdout} must select some but not all of the {len(imgs)} images.")
    rng = np.random.default_rng(conf.seed)
    train_names = [train_names[i] for i in rng.permutation(len(train_names))[: conf.max_images]]
    digest = _digest(conf, train_names + ["|"] + hold, teacher_sha)

    torch.manual_seed(conf.seed)
    net = fast_network(teacher)
    head = net.fast_distance_field_branch.train()
    opt = torch.optim.Adam(head.parameters(), lr=conf.lr)
    step, best = 0, (float("inf"), -1)
    last = out / "last.pt"
    if last.is_file():
        fix = f"delete {last} to start the run anew"
        state = load_checkpoint(last, "training state", fix)  # safe: tensors only
        if not {"optimizer", "step", "best"} <= set(state):
            raise ValueError(f"{last} is not a fast_df training state; {fix}.")
        if state.get("digest") != digest:
            raise ValueError(
                f"{last} is a run with other inputs (config, images or teacher); "
                "delete it or choose another 'out' to start anew."
            )
        head.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step, best = int(state["step"]), tuple(state["best"])
        logger.info("resuming %s at step %d", last, step)
    if step >= conf.steps:
        return out / "best.pt"

    train_set = build_cache(
        teacher,
        [imgs[n] for n in train_names],
        conf.flip,
        conf.windows,
        conf.window,
        conf.seed,
        "teacher fields (train)",
    )
    val_set = build_cache(
        teacher,
        [imgs[n] for n in hold],
        False,
        conf.windows,
        conf.window,
        conf.seed + 7,
        "teacher fields (held out)",
    )

    def evaluate() -> float:
        head.eval()
        with torch.no_grad():
            v = float(np.mean([_loss(head, [s], conf).item() for s in val_set]))
        head.train()
        return v

    order = np.random.default_rng(conf.seed + 1 + step).permutation(len(train_set))
    pos = 0
    bar = tqdm(total=conf.steps, initial=step, desc="fast DF head", unit="step")
    while step < conf.steps:
        for g in opt.param_groups:
            g["lr"] = _lr(conf, step)
        opt.zero_grad()
        if pos + conf.batch_size > len(order):
            order, pos = np.random.default_rng(conf.seed + 1 + step).permutation(len(train_set)), 0
        loss = _loss(head, [train_set[i] for i in order[pos : pos + conf.batch_size]], conf)
        loss.backward()
        total = loss.item()
        pos += conf.batch_size
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{total:.4f}")
        if step % conf.eval_every == 0 or step == conf.steps:
            v = evaluate()
            logger.info("step %d: held-out weighted L1 %.4f px", step, v)
            tqdm.write(f"step {step}: held-out weighted L1 {v:.4f} px")
            if v < best[0]:
                best = (v, step)
                _atomic_save(_checkpoint(net, conf, step, v), out / "best.pt")
            _atomic_save(
                {
                    "model": head.state_dict(),
                    "optimizer": opt.state_dict(),
                    "step": step,
                    "best": list(best),
                    "digest": digest,
                },  # fmt: skip
                last,
            )
    bar.close()
    (out / "summary.json").write_text(json.dumps({"best_step": best[1], "best_val_l1": best[0]}, indent=1))
    return out / "best.pt"


def _embedded_sha() -> str:
    from ..models.weights import embedded_weights

    return sha256(embedded_weights())


def _checkpoint(net: UPAL, conf: FastDFConfig, step: int, val: float) -> dict:
    return {
        "plloc_checkpoint": 1,
        "model": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "config": {"kind": KIND, **asdict(conf), "step": step, "val_l1": val},
    }
