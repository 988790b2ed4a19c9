"""The training loop: ``Trainer`` (teachers, batches, steps, checkpoints, resume, held-out checks),
``train`` and ``export_weights``. Options: ``plloc.train.config``; losses: ``plloc.train.losses``.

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
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..evaluation import point_errors
from ..io import digest, load_checkpoint, same_path
from ..matching import match_points
from ..models.upal import UPAL, dkd, nms_cells, soft_argmax_at
from ..models.weights import load_network, sha256, unreadable_checkpoint_reason
from .config import (
    BEFORE_OPTION,
    BUDGET_PROBE,
    BUDGET_SHARE,
    TrainConfig,
    check_max_minutes,
    device_for,
    wants_pairs,
)
from .homography import HomographyParams
from .losses import (
    descriptor_loss,
    df_loss,
    info_nce,
    inside_crop,
    reprojection_loss,
    warp_torch,
    weighted_bce,
)

__all__ = ["TrainConfig", "Trainer", "export_weights", "lr_at", "train"]

CHECKPOINT_VERSION = 1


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


class Trainer:
    def __init__(self, conf: TrainConfig):
        from .data import TrainSet, find_images
        from .pseudo_gt import PseudoGTConfig, cache_identities, load_fields, load_training_image

        self.conf = conf
        conf.check()  # before the pseudo-GT and teachers: a bad config fails at once
        if conf.threads:
            torch.set_num_threads(conf.threads)
        self.device = device_for(conf.device)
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
        self.train_set = TrainSet(train_imgs, fields_)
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
        torch.manual_seed(conf.seed)
        self.net = UPAL().to(self.device)
        self.frozen = [
            m for n, m in self.net.named_children() if conf.trainable is not None and n not in conf.trainable
        ]
        for m in self.frozen:
            m.requires_grad_(False)
        params = [p for p in self.net.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(params, lr=conf.lr, weight_decay=conf.weight_decay)
        self.step = 0
        self.rng = np.random.default_rng(conf.seed)
        # what a resumed run must share with the run it continues (content, not names)
        self.inputs = {
            "init_sha256": sha256(Path(conf.init)) if conf.init and Path(conf.init).is_file() else None,
            "desc_teacher_sha256": sha256(Path(conf.desc_teacher)),
            "heat_teachers_sha256": [sha256(Path(p)) for p in conf.heat_teachers],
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
                init = load_checkpoint(self.conf.init, "the init checkpoint", "fix 'init' in the config")
                self.net.load_state_dict(init["model"])
                tqdm.write(f"Initialised the model from {self.conf.init}.")
            return
        ckpt = load_checkpoint(last, "the run's last checkpoint", "delete it or choose another 'out'")
        self._check_resume(last, ckpt.get("config", {}))
        self.net.load_state_dict(ckpt["model"])
        st = ckpt["train_state"]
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
            free |= {"images", "desc_teacher", "heat_teachers", "init", "df_cache"}
        defaults = {**asdict(TrainConfig()), **BEFORE_OPTION}
        old, new = stored.get("train", {}), asdict(self.conf)
        diff = sorted(k for k in new if k not in free and old.get(k, defaults.get(k)) != new[k])
        if old_inputs is None:
            tqdm.write(f"{last} records no input identity (an older plloc); resuming on the config alone.")
        else:
            diff += sorted(k for k, v in self.inputs.items() if old_inputs.get(k) != v)
        if diff:
            hint = "".join(
                f' (a run started before {k} existed: add "{k}": {json.dumps(v)} to continue it)'
                for k, v in BEFORE_OPTION.items()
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
    def _teacher_targets(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Heatmap target and the descriptor teacher's Fn (None where no loss needs it)."""
        outs: dict[UPAL, object] = {}  # one forward per teacher, whatever its roles

        def dense(t: UPAL):
            if t not in outs:
                outs[t] = t.forward_dense(image)
            return outs[t]

        with _autocast(self.device, self.conf.precision):
            heats = [dense(t).heatmap.float() for t in self.heat_teachers]
            fn = dense(self.desc_teacher).features if self.conf.w_desc > 0 else None
        return torch.stack(heats).amax(0), fn

    def _wants_pairs(self) -> bool:
        return wants_pairs(self.conf)

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        conf = self.conf
        image = batch["image"]
        target, tfn = self._teacher_targets(image)
        with _autocast(self.device, conf.precision):
            out = self.net.forward_dense(image)
            descs, tdescs, keypoints, soft = [], [], [], []
            for b in range(image.shape[0]):
                if conf.w_reproj > 0:  # soft-argmax positions keep their gradient
                    kp_soft, _, _ = dkd(out.heatmap[b].float(), conf.desc_keypoints, conf.nms_radius)
                    soft.append(kp_soft)
                    kpts = kp_soft.detach()
                else:
                    kpts, _, _ = dkd(out.heatmap[b].detach(), conf.desc_keypoints, conf.nms_radius)
                keypoints.append(kpts.detach().float())
                if conf.w_desc > 0 or conf.w_desc_nce > 0:
                    descs.append(self.net.descriptor_branch(out.features[b], kpts))
                if conf.w_desc > 0:
                    with torch.no_grad():
                        tdescs.append(self.desc_teacher.descriptor_branch(tfn[b], kpts))
        heat = weighted_bce(out.heatmap.float(), target, conf.lambda_bce)
        dfl = df_loss(out.distance_field.float(), batch["df"], batch["df_valid"], conf.df_min)
        if tdescs:
            d, td = torch.cat(descs).float(), torch.cat(tdescs).float()
            desc = descriptor_loss(d, td) if len(d) else heat * 0
        else:
            desc = heat.detach() * 0
        total = conf.w_heat * heat + conf.w_df * dfl + conf.w_desc * desc
        out_losses = {"total": total, "heat": heat, "df": dfl, "desc": desc}
        if conf.w_kp > 0:
            terms = []
            for b in range(image.shape[0]):
                t = target[b]
                rows, cols = nms_cells(t, conf.desc_keypoints, conf.nms_radius)
                if len(rows):
                    kt, _ = soft_argmax_at(t, rows, cols, conf.nms_radius)
                    ks, _ = soft_argmax_at(out.heatmap[b].float(), rows, cols, conf.nms_radius)
                    terms.append(((ks - kt) ** 2).sum(1).add(1e-8).sqrt().mean())
            if terms:
                kp = torch.stack(terms).mean()
                out_losses["total"] = out_losses["total"] + conf.w_kp * kp
                out_losses["kp"] = kp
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
                nce.append(info_nce(descs[k][inside].float(), db.float(), conf.desc_nce_temperature))
            if nce:
                n = torch.stack(nce).mean()
                out_losses["total"] = out_losses["total"] + conf.w_desc_nce * n
                out_losses["desc_nce"] = n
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
        return out_losses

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
    check_max_minutes(max_minutes)  # before the pseudo-GT and teachers are loaded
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
