"""Checkpoint loading: plloc checkpoints, the official UPAL layout, ALIKED ``.pth``.

* plloc checkpoint: ``{"plloc_checkpoint": 1, "model": state_dict, "config": {...}}``
  (what ``plloc.train`` writes; fp16 tensors allowed).
* official UPAL (``upal.tar``): the state dict is ``ckpt["model"]`` if present, else the
  object; keys are renamed to the text after their last ``extractor.``.
* ALIKED (aliked-n16 / aliked-n32): point branch only; keys ``block*``/``conv*`` ->
  ``encoder_backbone.*``, ``score_head.*`` -> ``keypoint_and_junction_branch.score_head.*``,
  ``desc_head.*`` -> ``descriptor_branch.*``. Such models have no distance field, so
  lines come from the classical LSD.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from .upal import UPAL

EMBEDDED_DIR = Path(__file__).resolve().parent.parent / "weights"
EMBEDDED_NAME = "plloc_upal.pt"
# names that ``--weights`` / ``load_model`` take for the embedded models (a file of that name
# is given with a path, e.g. ./fast): "upal" the paper's architecture, "fast" the same point
# branch with the cheap distance-field head (plloc.models.fast), "default" the one used when
# no weights are given
EMBEDDED_MODELS = {"upal": "plloc_upal.pt", "fast": "plloc_fast.pt"}
DEFAULT_MODEL = "upal"


def embedded_name(weights) -> str | None:
    """The embedded model that ``weights`` names (None, "default", "upal", "fast"), or None
    when it is a file path."""
    if weights is None or str(weights) == "default":
        return DEFAULT_MODEL
    return str(weights) if str(weights) in EMBEDDED_MODELS else None


def _to_state_dict(ckpt) -> tuple[dict, str]:
    if not isinstance(ckpt, dict):
        raise ValueError(f"Checkpoint holds a {type(ckpt).__name__}, not a state dict.")
    if ckpt.get("plloc_checkpoint") is not None:
        return dict(ckpt["model"]), "plloc"
    sd = ckpt["model"] if isinstance(ckpt.get("model"), dict) else ckpt
    sd = {k: v for k, v in sd.items() if isinstance(v, torch.Tensor)}
    if any("extractor." in k for k in sd):
        return {k.rsplit("extractor.", 1)[1]: v for k, v in sd.items() if "extractor." in k}, "upal"
    if any(k.startswith("desc_head.") for k in sd) and any(k.startswith("block1.") for k in sd):
        out = {}
        for k, v in sd.items():
            if k.startswith(("block", "conv")):
                out["encoder_backbone." + k] = v
            elif k.startswith("score_head."):
                out["keypoint_and_junction_branch." + k] = v
            elif k.startswith("desc_head."):
                out["descriptor_branch." + k[len("desc_head.") :]] = v
            else:
                out[k] = v
        return out, "aliked"
    return sd, "upal"


def build_from_state_dict(sd: dict, source: str = "checkpoint") -> UPAL:
    """Build the network that fits a (renamed) state dict and load it strictly."""
    agg = sd.get("descriptor_branch.agg_weights")
    if agg is None:
        raise ValueError(
            f"{source} is not a UPAL/ALIKED/plloc checkpoint: it has no "
            "'descriptor_branch.agg_weights' (or 'desc_head.agg_weights') entry. "
            f"First keys: {sorted(sd)[:8]}"
        )
    with_df = any(k.startswith("distance_field_branch.") for k in sd)
    fast = any(k.startswith("fast_distance_field_branch.") for k in sd)
    net = UPAL(
        num_samples=int(agg.shape[0]), with_distance_field=with_df and not fast, fast_distance_field=fast
    )
    expected = net.state_dict()
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    wrong = sorted(k for k in expected if k in sd and tuple(sd[k].shape) != tuple(expected[k].shape))
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:10]}{' ...' if len(unexpected) > 10 else ''}")
        if wrong:
            parts.append(
                "shape mismatch "
                + ", ".join(f"{k}: {tuple(sd[k].shape)} vs {tuple(expected[k].shape)}" for k in wrong[:5])
            )
        raise ValueError(
            f"{source} does not match the UPAL architecture: " + "; ".join(parts) + ". "
            "Pass a plloc checkpoint, the official upal.tar or an ALIKED .pth."
        )
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()})
    return net.eval()


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def embedded_weights(name: str = DEFAULT_MODEL) -> Path:
    """Path of an embedded model's weights (``EMBEDDED_MODELS``), verified against their checksum."""
    if name not in EMBEDDED_MODELS:
        raise ValueError(f"Unknown embedded model {name!r}; choose one of {sorted(EMBEDDED_MODELS)}.")
    path = EMBEDDED_DIR / EMBEDDED_MODELS[name]
    sums = EMBEDDED_DIR / "SHA256SUMS"
    if not path.is_file():
        raise FileNotFoundError(
            f"No embedded default weights in this plloc build ({path} is absent). "
            "Pass weights explicitly: a plloc checkpoint from `plloc train`, the official "
            "upal.tar, or an ALIKED .pth (e.g. --weights aliked-n16.pth)."
        )
    if sums.is_file():
        expected = {ln.split()[1]: ln.split()[0] for ln in sums.read_text().splitlines() if ln.strip()}
        if expected.get(path.name) not in (None, sha256(path)):
            raise ValueError(
                f"Checksum mismatch for the embedded weights {path}: the file is corrupt. Reinstall plloc."
            )
    return path


def state_dict_digest(net: torch.nn.Module) -> str:
    """sha256 over a network's parameters and buffers (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256()
    for k, v in sorted(net.state_dict().items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def unreadable_checkpoint_reason(path: Path, error: Exception) -> str:
    """Why ``torch.load(path, weights_only=True)`` raised ``error``, in words for a user (never
    torch's advice to load with weights_only=False)."""
    text = str(error).strip()
    if "Unsupported global" in text:
        return "it holds Python objects, not only tensors (plloc loads weights safely and refuses it)"
    if path.stat().st_size == 0:
        return "the file is empty"
    if "weights_only" in text or isinstance(error, (KeyError, EOFError)):
        return "not a torch checkpoint file"
    return text.splitlines()[-1] if text else ""


def load_network(weights: str | Path | None, with_sha256: bool = False):
    """Load a network (``weights``: a checkpoint path, or an embedded model's name: None /
    "default", "upal", "fast"). Returns (network, checkpoint kind, stored config), plus the
    sha256 of the weights file with ``with_sha256``."""
    name = embedded_name(weights)
    path = embedded_weights(name) if name is not None else Path(weights)
    if not path.is_file():
        raise FileNotFoundError(
            f"Weights file not found: {path}. Pass a checkpoint file or an embedded model: "
            f"{', '.join(sorted(EMBEDDED_MODELS))} (default: {DEFAULT_MODEL})."
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for bad files
        why = unreadable_checkpoint_reason(path, e)[:160]
        raise ValueError(
            f"Cannot read checkpoint {path}: {type(e).__name__}: {why}. "
            "Pass a plloc checkpoint, the official upal.tar or an ALIKED .pth."
        ) from None
    sd, kind = _to_state_dict(ckpt)
    config = ckpt.get("config", {}) if kind == "plloc" else {}
    net = build_from_state_dict(sd, source=str(path))
    if with_sha256:
        return net, kind, config, sha256(path)
    return net, kind, config
