"""What a run optimises and how: the losses (Lovasz-softmax, cross entropy, inverse-frequency
weighted cross entropy), SGD with the paper's momentum, the lr schedules as config.json records
them, the mixed-precision scaler and the device."""
from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional

from labelgen.common.errors import ConfigError
from labelgen.grid import IGNORE
from occnet.learn.config import MOMENTUM
from occnet.learn.lovasz import lovasz_softmax

LOSSES = ("lovasz", "ce", "wce", "lovasz+ce")
PLATEAU = {"mode": "max", "factor": 0.9, "patience": 2}  # torch semantics: decay after the 3rd flat epoch
COSINE_FLOOR = 0.02     # cosine schedule ends at lr x this
SCHEDULES = ("plateau", "cosine")


def _choice(param: str, value, allowed) -> None:
    if value not in allowed:
        raise ConfigError(f"{param} {value}: unknown {param}; expected one of {', '.join(allowed)}",
                          param=param, value=value)


def scheduler_config(schedule: str, epochs: int, lr: float) -> dict:
    """What config.json records of the lr schedule; make_scheduler builds it from exactly this."""
    if schedule == "plateau":
        return {"type": "ReduceLROnPlateau(val_miou)", **PLATEAU}
    return {"type": "CosineAnnealingLR(per epoch)", "T_max": max(int(epochs), 1), "eta_min": float(lr) * COSINE_FLOOR}


def make_scheduler(opt, cfg: dict):
    if cfg["type"].startswith("ReduceLROnPlateau"):
        return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, **PLATEAU)
    return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg["T_max"], eta_min=cfg["eta_min"])


def make_optimizer(model, lr: float):
    """SGD with the paper's momentum."""
    return torch.optim.SGD(model.parameters(), lr=lr, momentum=MOMENTUM)


def make_scaler(dev: torch.device):
    """Loss scaling for mixed precision on CUDA; disabled (a plain step) elsewhere."""
    return torch.amp.GradScaler("cuda", enabled=dev.type == "cuda")


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"device {device!r}: expected auto, cpu, cuda or cuda:N", param="device", value=device) from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device}: CUDA is not available here (use cpu or auto)", param="device", value=device)
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r}: expected auto, cpu, cuda or cuda:N", param="device", value=device)
    return dev


def class_weights(counts: np.ndarray) -> list[float]:
    """Inverse-frequency weights w_c = N / (3 n_c) (1 for balanced classes); 0 for an absent class."""
    counts = np.asarray(counts, np.float64)
    w = np.where(counts > 0, counts.sum() / (len(counts) * np.maximum(counts, 1)), 0.0)
    return [float(v) for v in w]


def _ce(logits, y, weight=None):
    """Cross entropy over non-ignored cells; 0 (with a graph) when none is valid."""
    if not (y != IGNORE).any():
        return logits.sum() * 0.0
    return functional.cross_entropy(logits, y, weight=weight, ignore_index=IGNORE)


def make_loss(name: str, weights: list[float] | None, device):
    """Loss name -> fn(logits (B, 3, H, W) float32, labels (B, H, W) int64) -> scalar."""
    _choice("loss", name, LOSSES)
    w = torch.tensor(weights, dtype=torch.float32, device=device) if weights else None
    return {
        "lovasz": lambda z, y: lovasz_softmax(z.softmax(1), y, ignore=IGNORE),
        "ce": lambda z, y: _ce(z, y),
        "wce": lambda z, y: _ce(z, y, w),
        "lovasz+ce": lambda z, y: lovasz_softmax(z.softmax(1), y, ignore=IGNORE) + _ce(z, y),
    }[name]
