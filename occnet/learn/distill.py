"""Knowledge distillation (Hinton et al. 2015): a trained, calibrated net (the teacher) as soft
targets for the net being trained (the student), beside the lidar labels.

The teacher's soft targets are its calibrated probabilities at distillation temperature T:
p_t = softmax(z_t / (T_cal T)), with T_cal the temperature `occ calibrate` fit on the val split
(so at T = 1 they are the calibrated probabilities themselves). The student's are
p_s = softmax(z_s / T). The term added to the run's loss is weight x T^2 x KL(p_t || p_s),
averaged over the cells that have a label (T^2 keeps its gradient's scale as T grows, as in the
paper). The teacher sees the same augmented input frames as the student, in eval mode, without
gradients. It must have the run's grid, K, input depth and classes; an uncalibrated one is refused.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from labelgen.common.errors import DataError
from labelgen.common.hashing import sha256_file
from labelgen.grid import IGNORE, GridSpec


class Teacher:
    """A loaded teacher net: soft targets and the distillation term for a batch of student logits."""

    def __init__(self, net: torch.nn.Module, calibration_temperature: float, temperature: float, weight: float):
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.calibration_temperature, self.temperature, self.weight = float(calibration_temperature), float(temperature), float(weight)

    def to(self, device) -> "Teacher":
        self.net = self.net.to(device)
        return self

    @torch.no_grad()
    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) float input -> (B, C, H, W) float32 teacher logits (eval mode: BatchNorm's running statistics)."""
        return self.net.eval()(x).float()

    def loss(self, z: torch.Tensor, zt: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """weight x T^2 x KL(p_t || p_s) over cells with a label, from student logits z, teacher logits zt."""
        return self.weight * distill_loss(z, zt, y, self.calibration_temperature, self.temperature)


def distill_loss(z: torch.Tensor, zt: torch.Tensor, y: torch.Tensor, calibration_temperature: float = 1.0,
                 temperature: float = 1.0) -> torch.Tensor:
    """T^2 x mean over labelled cells of KL(softmax(zt / (T_cal T)) || softmax(z / T)); z, zt (B, C, H, W)
    logits, y (B, H, W) labels (IGNORE cells left out); 0 (with a graph) when no cell has a label."""
    valid = y != IGNORE
    if not valid.any():
        return z.sum() * 0.0
    t = float(temperature)
    log_ps = F.log_softmax(z / t, 1)
    log_pt = F.log_softmax(zt / (float(calibration_temperature) * t), 1)
    kl = (log_pt.exp() * (log_pt - log_ps)).sum(1)  # (B, H, W), >= 0, 0 where the two agree
    return t * t * kl[valid].mean()


def load_teacher(path, cfg, temperature: float, weight: float) -> tuple[Teacher, dict]:
    """The checkpoint at path as the teacher of run cfg (occnet.config.TrainConfig) -> (Teacher, the
    config.json `distill` record). DataError naming the file when its grid, K, input depth or classes
    differ from the run's, or it is not calibrated."""
    from occnet.learn.model import load_model
    path = Path(path)
    net, c = load_model(path)  # StoreError (one line) when damaged or not a checkpoint of occ train
    if not isinstance(c.get("grid"), dict) or GridSpec.from_dict(c["grid"]) != GridSpec.from_dict(cfg.grid):
        raise DataError(f"{path}: teacher grid {c.get('grid')} differs from this run's {cfg.grid} (the store's grid); "
                        f"--teacher needs a net trained on this grid")
    if c.get("frames") != cfg.frames:
        raise DataError(f"{path}: teacher K={c.get('frames')} differs from this run's K={cfg.frames}; "
                        f"--teacher needs a net trained on the same inputs")
    if c.get("inputs", "radar") != cfg.inputs:  # the teacher sees the student's input batch
        raise DataError(f"{path}: teacher inputs {c.get('inputs', 'radar')!r} differ from this run's {cfg.inputs!r}; "
                        f"--teacher needs a net of the same --inputs")
    for key, want in (("in_channels", cfg.model["in_channels"]), ("n_classes", cfg.model.get("n_classes"))):
        if c["model"].get(key) != want:
            raise DataError(f"{path}: teacher {key} {c['model'].get(key)} differs from this run's {want}")
    cal = c.get("calibration")
    if not cal:
        raise DataError(f"{path}: teacher is not calibrated; its probabilities are the soft targets, so run "
                        f"`occ calibrate --checkpoint {path}` first")
    rec = {"teacher": str(path.resolve()), "sha256": sha256_file(path), "model": c["model"],
           "calibration_temperature": float(cal["temperature"]), "temperature": float(temperature),
           "weight": float(weight), "loss": "weight x T^2 x KL(softmax(z_t / (T_cal T)) || softmax(z / T)), labelled cells"}
    return Teacher(net, cal["temperature"], temperature, weight), rec


def run_teacher(cfg) -> Teacher | None:
    """The Teacher that run cfg's `distill` record names (None without one), loaded again and checked;
    DataError when the file changed since the config recorded it (another sha256)."""
    if cfg.distill is None:
        return None
    d = cfg.distill
    teacher, rec = load_teacher(d["teacher"], cfg, d["temperature"], d["weight"])
    if rec["sha256"] != d["sha256"]:
        raise DataError(f"{d['teacher']}: changed since the run's config recorded it (sha256 {rec['sha256'][:12]}, "
                        f"recorded {d['sha256'][:12]}); make the config again")
    return teacher
